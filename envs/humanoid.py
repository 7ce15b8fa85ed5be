"""The humanoid body: its MJCF, observation and dense reward terms (README: observations, rewards).

Shared by run-to-goal (walker), you-shall-not-pass (walker and blocker) and sumo (fighter). All functions take the
game and one player index and are pure.

What changed for MJX, against the gym humanoid in the original scenes (envs/assets/humanoid.xml has the details):
- Contacts are explicit pairs only: 8 geoms per humanoid (chest, butt, shins, feet, hands) with the ground
  (condim 3) and with the other humanoid's 8 (condim 1, frictionless, as the original), 80 pairs in a scene
  against the original's 609 (643 with the sumo arena); you-shall-not-pass adds the head, waists and arms to the
  pairs across the agents (`CROSS_GEOMS`, 241 pairs), sumo those and the thighs (305 pairs: every geom meets the
  other fighter); envs/you_shall_not_pass.py and envs/sumo.py say why.
- Newton with few iterations instead of PGS with 1000; the integrator choice is per game (see the game modules).
- The forward reward divides by the original's physics timestep, ORIGINAL_TIMESTEP, as the original does (it
  used `model.opt.timestep`, not the env step), so the reward scale does not depend on our integrator settings.

What each rule reads, as the original (gym_compete agents/humanoid*.py): heights (survive, done, fallen) and the
goal distance from the torso's qpos; the forward reward and the goal test from the centre of mass (the
mass-weighted xipos / `com_subtree` of the torso), here `Game.mass_center` at the current qpos; the control cost
on the raw action for the walker and the blocker, on the action clipped to the ctrlrange for the sumo fighter.
Masses and inertias are MuJoCo 1.31's (envs/scene.py), so the cinert block of the observation is the original's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

AGENT_FILE = "humanoid.xml"
CROSS_GEOMS = ("head", "uwaist", "lwaist", "right_uarm1", "right_larm", "left_uarm1", "left_larm")
"""Geoms that meet the other humanoid beyond the 8 contact geoms (envs/scene.py `SceneSpec.cross_geoms`) in the
games where humanoids fight body to body, you-shall-not-pass and sumo: without them arms, waists and heads pass
through the other agent (envs/you_shall_not_pass.py and envs/sumo.py say what it changed)."""
THIGHS = ("right_thigh1", "left_thigh1")
"""The thigh capsules: sumo pairs them across the agents too (`CROSS_GEOMS` + `THIGHS`: every humanoid geom meets
the other fighter; envs/sumo.py)."""
OBS_DIM = 380
ACT_DIM = 17
NQ = 24
NV = 23
NBODY = 13
ORIGINAL_TIMESTEP = 0.003
"""The original's physics timestep, the divisor of the forward reward (0.25 * delta x / 0.003)."""
FORWARD_WEIGHT = 0.25
CTRL_WEIGHT = 0.1
CONTACT_WEIGHT = 0.5e-6
CONTACT_COST_MAX = 10.0
SURVIVE_REWARD = 5.0
STAND_HEIGHT = 1.0
"""Torso z (above the ground) at or above which a humanoid is standing: +5 survive reward, else -5."""
WALKER_DONE_HEIGHT = 0.8
"""A walker whose torso z is below this is done (run-to-goal ends when both are done)."""
WALKER_FALLEN_HEIGHT = 0.3
"""You-shall-not-pass: a walker at or below this has fallen; a blocker above it is standing."""
SUMO_FALL_MARGIN = 0.5
"""Sumo: a fighter whose torso is below arena height + this has fallen."""


def observe(game, data, me: int) -> jax.Array:
  """[380] own qpos 24, own qvel 23, cinert 13x10, cvel 13x6, qfrc_actuator of own 23 dofs, clipped cfrc_ext
  13x6, opponent qpos 24."""
  agent = game.agents[me]
  return jnp.concatenate([
      game.qpos_of(data, me),
      game.qvel_of(data, me),
      data._impl.cinert[agent.bodies].reshape(-1),
      data.cvel[agent.bodies].reshape(-1),
      data.qfrc_actuator[agent.qvel],
      game.cfrc_ext_of(data, me),
      game.qpos_of(data, 1 - me),
  ])


def mass_center_x(game, data, me: int) -> jax.Array:
  """[] x of the agent's centre of mass at `data.qpos`: the mass-weighted x of its 13 bodies (`Game.mass_center`)."""
  return game.mass_center(data)[me, 0]


def torso_z(game, data, me: int) -> jax.Array:
  """[] the torso's height, qpos z of the free joint (the original's `get_qpos()[2]`)."""
  return data.qpos[game.agents[me].qpos[2]]


def _common_costs(game, data, action: jax.Array, me: int, ground: float) -> dict[str, jax.Array]:
  """Terms that every humanoid pays: control and contact cost, and the survive bonus."""
  ctrl = CTRL_WEIGHT * jnp.sum(jnp.square(action))
  cfrc = data._impl.cfrc_ext[game.agents[me].bodies]
  contact = jnp.minimum(CONTACT_WEIGHT * jnp.sum(jnp.square(cfrc)), CONTACT_COST_MAX)
  standing = torso_z(game, data, me) - ground >= STAND_HEIGHT
  survive = jnp.where(standing, jnp.float32(SURVIVE_REWARD), jnp.float32(-SURVIVE_REWARD))
  return {"ctrl": ctrl, "contact": contact, "survive": survive}


def walker_reward(game, prev, data, action: jax.Array, me: int, goal_x: float,
                  com_x: tuple[jax.Array, jax.Array] | None = None) -> dict[str, jax.Array]:
  """Dense reward of a humanoid walking toward `goal_x`: the terms and their sum under 'move'.

  forward = 0.25 * (delta of the mass-weighted x) / 0.003, signed toward the goal; goal_dist = -|root x - goal|.
  `action` is raw (not clipped), as the original charges it. `com_x`: (before, after) x of the centre of mass if
  the caller has them (`Game.mass_center`), else they are computed here.
  """
  if com_x is None:
    com_x = (mass_center_x(game, prev, me), mass_center_x(game, data, me))
  delta = com_x[1] - com_x[0]
  forward = FORWARD_WEIGHT * delta / ORIGINAL_TIMESTEP * (1.0 if goal_x > 0 else -1.0)
  goal_dist = -jnp.abs(game.qpos_of(data, me)[0] - goal_x)
  costs = _common_costs(game, data, action, me, 0.0)
  move = forward - costs["ctrl"] - costs["contact"] + costs["survive"] + goal_dist
  return {"forward": forward, **costs, "goal_dist": goal_dist, "move": move}


def blocker_reward(game, data, action: jax.Array, me: int) -> dict[str, jax.Array]:
  """Dense reward of the you-shall-not-pass blocker: cheap actions and contacts, stay up.

  (The original also adds the walker's goal distance to the blocker's `reward_move` info entry, after the reward
  has been taken; it never reaches the blocker's reward, so it is not here.)
  """
  costs = _common_costs(game, data, action, me, 0.0)
  move = -costs["ctrl"] - costs["contact"] + costs["survive"]
  zero = jnp.zeros((), jnp.float32)
  return {"forward": zero, **costs, "goal_dist": zero, "move": move}


def fighter_reward(game, data, action: jax.Array, me: int, ground: float) -> dict[str, jax.Array]:
  """Dense reward of a sumo humanoid: stay central, cheap actions and contacts, stay up (ground = arena top).

  The control cost is on the action clipped to the ctrlrange, as the original's HumanoidFighter.
  """
  center = -jnp.linalg.norm(game.qpos_of(data, me)[:2])
  costs = _common_costs(game, data, game.clip_actions(action), me, ground)
  return {"center": center, **costs, "move": center - costs["ctrl"] - costs["contact"] + costs["survive"]}


def walker_done(game, data, me: int) -> jax.Array:
  """[] bool: run-to-goal's 'done' of a walker (torso z < 0.8)."""
  return torso_z(game, data, me) < WALKER_DONE_HEIGHT


def walker_fallen(game, data, me: int) -> jax.Array:
  """[] bool: you-shall-not-pass's fall of the walker (torso z <= 0.3)."""
  return torso_z(game, data, me) <= WALKER_FALLEN_HEIGHT


def scored(game, data, me: int, goal_x: float, x: jax.Array | None = None) -> jax.Array:
  """[] bool: the agent's centre of mass (torso subtree com, as the original) is past its goal line.

  x: that centre's x if the caller has it (`Game.mass_center`)."""
  x = mass_center_x(game, data, me) if x is None else x
  return x > goal_x if goal_x > 0 else x < goal_x
