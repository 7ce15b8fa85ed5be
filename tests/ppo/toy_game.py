"""Tiny analytic two-player games with the `envs` Game API and no MJX, for fast PPO tests on the CPU.

`PointRace`: each player is a 2-D point mass that races to its own target; reward is the progress towards it
plus 1 on arrival, and the first to arrive wins (both on the same step: a tie). Steps past `episode_length`
truncate. A random policy earns about 0; one that heads straight for its target earns 1 + its start distance
- 0.15 (mean ~1.75); a player that does not move never arrives.

`CueRecall`: a memory task. At the first step each player sees a cue of +-1, afterwards only zeros; every step
pays clip(action) * cue. A memoryless policy can earn at most 1 per episode, one that remembers the cue up to
`episode_length`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import NO_WINNER, State


class PointRace:
  name = "point_race"
  obs_dim = 6
  act_dim = 2
  episode_length = 30
  speed = 0.1
  goal_radius = 0.15
  goal_reward = 1.0
  min_start_dist = 0.3
  max_start_dist = 1.5
  metric_keys = ("reward/progress", "reward/goal")

  def __init__(self):
    self.ctrl_low = -jnp.ones((self.act_dim,), jnp.float32)
    self.ctrl_high = jnp.ones((self.act_dim,), jnp.float32)

  def _observe(self, pos: jax.Array, target: jax.Array) -> jax.Array:
    """[2, 6]: own position, own target relative to it, the other player's position."""
    return jnp.concatenate([pos, target - pos, pos[::-1]], axis=-1)

  def reset(self, key: jax.Array) -> State:
    k_pos, k_angle, k_dist, k_next = jax.random.split(key, 4)
    pos = jax.random.uniform(k_pos, (2, 2), minval=-1.0, maxval=1.0)
    # Targets at 0.3 to 1.5 from the start, so that nobody arrives without moving.
    angle = jax.random.uniform(k_angle, (2,), maxval=2 * jnp.pi)
    dist = jax.random.uniform(k_dist, (2, 1), minval=self.min_start_dist, maxval=self.max_start_dist)
    target = pos + dist * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    zeros = jnp.zeros((2,), jnp.float32)
    return State(
        data={"pos": pos, "target": target},
        obs=self._observe(pos, target),
        reward=zeros,
        terminated=jnp.bool_(False),
        truncated=jnp.bool_(False),
        winner=jnp.int32(NO_WINNER),
        step=jnp.int32(0),
        metrics={k: zeros for k in self.metric_keys},
        info={"key": k_next},
    )

  def step(self, state: State, actions: jax.Array) -> State:
    actions = jnp.clip(actions, self.ctrl_low, self.ctrl_high)
    pos, target = state.data["pos"], state.data["target"]
    new_pos = pos + self.speed * actions
    prev_dist = jnp.linalg.norm(target - pos, axis=-1)
    dist = jnp.linalg.norm(target - new_pos, axis=-1)
    arrived = dist < self.goal_radius
    progress = prev_dist - dist
    goal = self.goal_reward * arrived.astype(jnp.float32)
    terminated = jnp.any(arrived)
    winner = jnp.where(arrived[0] & ~arrived[1], 0, jnp.where(arrived[1] & ~arrived[0], 1, NO_WINNER))
    step = state.step + 1
    return state.replace(
        data={"pos": new_pos, "target": target},
        obs=self._observe(new_pos, target),
        reward=progress + goal,
        terminated=terminated,
        truncated=(step >= self.episode_length) & ~terminated,
        winner=winner.astype(jnp.int32),
        step=step,
        metrics={"reward/progress": progress, "reward/goal": goal},
    )


class CueRecall:
  name = "cue_recall"
  obs_dim = 2
  act_dim = 1
  episode_length = 6
  metric_keys = ("reward/recall",)

  def __init__(self):
    self.ctrl_low = -jnp.ones((self.act_dim,), jnp.float32)
    self.ctrl_high = jnp.ones((self.act_dim,), jnp.float32)

  def reset(self, key: jax.Array) -> State:
    k_cue, k_next = jax.random.split(key)
    cue = jnp.where(jax.random.bernoulli(k_cue, 0.5, (2,)), 1.0, -1.0)
    zeros = jnp.zeros((2,), jnp.float32)
    return State(
        data={"cue": cue},
        obs=jnp.stack([cue, jnp.ones((2,))], axis=-1),
        reward=zeros,
        terminated=jnp.bool_(False),
        truncated=jnp.bool_(False),
        winner=jnp.int32(NO_WINNER),
        step=jnp.int32(0),
        metrics={k: zeros for k in self.metric_keys},
        info={"key": k_next},
    )

  def step(self, state: State, actions: jax.Array) -> State:
    actions = jnp.clip(actions, self.ctrl_low, self.ctrl_high)
    reward = actions[:, 0] * state.data["cue"]
    step = state.step + 1
    return state.replace(
        obs=jnp.zeros((2, self.obs_dim), jnp.float32),
        reward=reward,
        terminated=step >= self.episode_length,
        truncated=jnp.bool_(False),
        winner=jnp.int32(NO_WINNER),
        step=step,
        metrics={"reward/recall": reward},
    )
