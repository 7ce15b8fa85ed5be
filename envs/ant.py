"""The ant body: its MJCF, observation and dense reward terms (README: observations, rewards).

Shared by run-to-goal (runner) and sumo (fighter). All functions take the game and one player index and are pure.

What each rule reads, as the original (gym_compete agents/ant.py, ant_fighter.py): heights, the sumo centre
distance and the done/fall tests from the torso's qpos (free joint position); the runner's progress and goal
test from the torso's subtree centre of mass (`get_body_com`, i.e. `com_subtree`), here `Game.mass_center` at the
current qpos; the control cost on the raw action (neither the runner nor the sumo ant clips it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

AGENT_FILE = "ant.xml"
OBS_DIM = 122
ACT_DIM = 8
STAND_HEIGHT = 0.28
"""An ant whose torso is below this (above the ground) is down: done in run-to-goal, fallen in sumo."""
THIGHS = ("front_left_thigh", "front_right_thigh", "back_left_thigh", "back_right_thigh")
HIPS = ("front_left_hip", "front_right_hip", "back_left_hip", "back_right_hip")
"""The ant's geoms outside its contact class (they meet neither the ground nor the other ant in our games;
`SceneSpec.cross_extra` can pair them across the agents, as experiments/parity_knobs.py's `extra=` knob does)."""


def observe(game, data, me: int) -> jax.Array:
  """[122] own qpos 15 (absolute x, y), own qvel 14, clipped cfrc_ext of own 13 bodies (78), opponent qpos 15."""
  return jnp.concatenate([
      game.qpos_of(data, me),
      game.qvel_of(data, me),
      game.cfrc_ext_of(data, me),
      game.qpos_of(data, 1 - me),
  ])


def torso_qpos(game, data, me: int) -> jax.Array:
  """[3] the torso's position (free joint qpos[0:3])."""
  return data.qpos[game.agents[me].qpos[:3]]


def runner_reward(game, prev, data, action: jax.Array, me: int, goal_x: float,
                  com_x: tuple[jax.Array, jax.Array] | None = None) -> dict[str, jax.Array]:
  """Dense reward of an ant running toward `goal_x`: the terms and their sum under 'move'.

  forward = delta of the subtree com's x over the env step / dt, signed toward the goal. `com_x`: (before, after)
  if the caller has them (`Game.mass_center`), else they are computed here. `action`: raw (not clipped).
  """
  if com_x is None:
    com_x = (game.mass_center(prev)[me, 0], game.mass_center(data)[me, 0])
  forward = (com_x[1] - com_x[0]) / game.dt * jnp.sign(goal_x)
  ctrl = 0.5 * jnp.sum(jnp.square(action))
  contact = 0.5e-3 * jnp.sum(jnp.square(game.cfrc_ext_of(data, me)))
  survive = jnp.where(torso_qpos(game, data, me)[2] >= STAND_HEIGHT, 1.0, -1.0)
  return {"forward": forward, "ctrl": ctrl, "contact": contact, "survive": survive,
          "move": forward - ctrl - contact + survive}


def fighter_reward(game, data, action: jax.Array, me: int, ground: float) -> dict[str, jax.Array]:
  """Dense reward of a sumo ant: stay central, cheap actions and contacts, stay up (unclipped contact cost; the
  raw, unclipped action, as the original's AntFighter)."""
  pos = torso_qpos(game, data, me)
  center = -jnp.linalg.norm(pos[:2])
  ctrl = 0.1 * jnp.sum(jnp.square(action))
  cfrc = game.raw_cfrc_ext_of(data, me)
  contact = jnp.minimum(0.5e-6 * jnp.sum(jnp.square(cfrc)), 10.0)
  survive = jnp.where(pos[2] - ground >= STAND_HEIGHT, 5.0, -5.0)
  return {"center": center, "ctrl": ctrl, "contact": contact, "survive": survive,
          "move": center - ctrl - contact + survive}


def fallen(game, data, me: int, ground: float = 0.0) -> jax.Array:
  """[] bool: the runner's 'done' (torso qpos z below 0.28)."""
  return torso_qpos(game, data, me)[2] - ground < STAND_HEIGHT
