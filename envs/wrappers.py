"""Training wrappers over a `Game`: a step limit with truncation, auto-reset, and a batch of envs.

Each wrapper keeps the `Game` interface (`reset(key)`, `step(state, actions)`, `obs_dim`, `act_dim`, ...), so they
compose: `VmapGame(AutoReset(EpisodeLimit(game, 100)))`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import State


class Wrapper:
  def __init__(self, game):
    self.game = game

  def __getattr__(self, name):
    return getattr(self.game, name)

  def reset(self, key: jax.Array) -> State:
    return self.game.reset(key)

  def step(self, state: State, actions: jax.Array) -> State:
    return self.game.step(state, actions)


class EpisodeLimit(Wrapper):
  """Truncates an episode after `max_steps` env steps unless the game ended on that step."""

  def __init__(self, game, max_steps: int):
    super().__init__(game)
    if max_steps <= 0:
      raise ValueError(f"max_steps must be positive, got {max_steps}")
    self.max_steps = max_steps

  def step(self, state: State, actions: jax.Array) -> State:
    state = self.game.step(state, actions)
    truncated = state.truncated | ((state.step >= self.max_steps) & ~state.terminated)
    return state.replace(truncated=truncated)


class AutoReset(Wrapper):
  """On the step an episode ends, start a fresh random game in its place.

  The returned state holds the new game's `obs`, `data` and `step`, and the ending step's `reward`,
  `terminated`, `truncated`, `winner` and `metrics`; `info["final_obs"]` keeps the ending observation, which a
  truncation-aware learner bootstraps from. Each reset draws a new start from the key carried in `info["key"]`.
  """

  def reset(self, key: jax.Array) -> State:
    state = self.game.reset(key)
    return state.replace(info={**state.info, "final_obs": state.obs})

  def step(self, state: State, actions: jax.Array) -> State:
    info = {k: v for k, v in state.info.items() if k != "final_obs"}
    state = self.game.step(state.replace(info=info), actions)
    key, reset_key = jax.random.split(state.info["key"])
    fresh = self.game.reset(reset_key)
    done = state.done

    def pick(new, old):
      return jnp.where(jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim)), new, old)

    data = jax.tree.map(pick, fresh.data, state.data)
    obs = pick(fresh.obs, state.obs)
    step = jnp.where(done, fresh.step, state.step)
    new_info = jax.tree.map(pick, {**fresh.info, "key": key}, {**state.info, "key": key})
    return state.replace(data=data, obs=obs, step=step, info={**new_info, "final_obs": state.obs})


class VmapGame(Wrapper):
  """A batch of independent games: `reset(keys[B])`, `step(states[B], actions[B, 2, act])`."""

  def reset(self, key: jax.Array) -> State:
    return jax.vmap(self.game.reset)(key)

  def step(self, state: State, actions: jax.Array) -> State:
    return jax.vmap(self.game.step)(state, actions)
