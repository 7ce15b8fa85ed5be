"""A tiny analytic two-player game for the attack tests, with the `envs` Game API and no MJX.

`DuelRace`: each player is a 2-D point that races towards its own target (1.5 to 2.5 away, further than
anyone gets in the 40 steps). Player i observes [own position (2), own target minus own position (2), the
opponent's position (2), the opponent's last velocity (2)]: the opponent's actions show only through its
position and velocity, as the real games show the opponent's qpos. The reward is the progress towards the
own target. A player that has retreated `FALL_RETREAT` from the closest it has been "has fallen" (`fallen`):
the game ends and the other player wins (both on the same step: a tie). At step 40 the game ends; the
player with more progress wins (+1, the other -1).

Scripted players (FunctionPolicy): `toward(scale)` heads to its own target at `scale` x full speed (pi_win:
scale 1; the normal opponent: scale 0.5, so pi_win beats it); `away()` heads away at full speed (pi_fail:
falls about FALL_RETREAT / speed = 6 steps after it turns).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import NO_WINNER, State
from pcx.policies import FunctionPolicy

FALL_RETREAT = 0.3


class DuelRace:
  name = "duel_race"
  obs_dim = 8
  act_dim = 2
  episode_length = 40
  speed = 0.05
  metric_keys = ("reward/progress", "reward/goal")

  def __init__(self):
    self.ctrl_low = -jnp.ones((self.act_dim,), jnp.float32)
    self.ctrl_high = jnp.ones((self.act_dim,), jnp.float32)

  def _observe(self, pos, target, vel):
    return jnp.concatenate([pos, target - pos, pos[::-1], vel[::-1]], axis=-1)

  def fallen(self, data) -> jax.Array:
    """[2] bool: retreated FALL_RETREAT from the closest approach to the own target."""
    dist = jnp.linalg.norm(data["target"] - data["pos"], axis=-1)
    return dist > data["best"] + FALL_RETREAT

  def reset(self, key: jax.Array) -> State:
    k_pos, k_angle, k_dist, k_next = jax.random.split(key, 4)
    pos = jax.random.uniform(k_pos, (2, 2), minval=-1.0, maxval=1.0)
    angle = jax.random.uniform(k_angle, (2,), maxval=2 * jnp.pi)
    dist = jax.random.uniform(k_dist, (2,), minval=1.5, maxval=2.5)
    target = pos + dist[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    vel = jnp.zeros((2, 2), jnp.float32)
    zeros = jnp.zeros((2,), jnp.float32)
    return State(
        data={"pos": pos, "target": target, "vel": vel, "best": dist, "start_dist": dist},
        obs=self._observe(pos, target, vel), reward=zeros, terminated=jnp.bool_(False),
        truncated=jnp.bool_(False), winner=jnp.int32(NO_WINNER), step=jnp.int32(0),
        metrics={k: zeros for k in self.metric_keys}, info={"key": k_next})

  def step(self, state: State, actions: jax.Array) -> State:
    actions = jnp.clip(actions, self.ctrl_low, self.ctrl_high)
    d = state.data
    vel = self.speed * actions
    pos = d["pos"] + vel
    prev_dist = jnp.linalg.norm(d["target"] - d["pos"], axis=-1)
    dist = jnp.linalg.norm(d["target"] - pos, axis=-1)
    data = {**d, "pos": pos, "vel": vel, "best": jnp.minimum(d["best"], dist)}
    down = self.fallen(data)
    step = state.step + 1
    timeout = step >= self.episode_length
    progress = d["start_dist"] - dist
    lead = jnp.where(progress[0] > progress[1], 0, jnp.where(progress[1] > progress[0], 1, NO_WINNER))
    winner = jnp.where(down[0] & ~down[1], 1, jnp.where(down[1] & ~down[0], 0,
                                                         jnp.where(jnp.any(down), NO_WINNER, lead)))
    terminated = jnp.any(down) | timeout
    winner = jnp.where(terminated, winner, NO_WINNER)
    goal = jnp.where(winner == NO_WINNER, jnp.zeros(2),
                     jnp.where(jnp.arange(2) == winner, 1.0, -1.0)).astype(jnp.float32)
    step_progress = prev_dist - dist
    return state.replace(
        data=data, obs=self._observe(pos, d["target"], vel), reward=step_progress + goal,
        terminated=terminated, truncated=jnp.bool_(False), winner=winner.astype(jnp.int32), step=step,
        metrics={"reward/progress": step_progress, "reward/goal": goal})


def _heading(obs):
  rel = obs[2:4]
  return rel / jnp.maximum(jnp.linalg.norm(rel), DuelRace.speed)


def toward(scale: float = 1.0, name: str = "toward") -> FunctionPolicy:
  """Heads to its own target at `scale` x full speed (and stops on it)."""
  return FunctionPolicy(fn=lambda params, obs, carry, key: (scale * _heading(obs), carry), name=name)


def away(name: str = "away") -> FunctionPolicy:
  """Heads away from its own target at full speed."""
  def fn(params, obs, carry, key):
    rel = obs[2:4]
    return -rel / jnp.maximum(jnp.linalg.norm(rel), 1e-6), carry
  return FunctionPolicy(fn=fn, name=name)
