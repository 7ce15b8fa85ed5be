"""One seat of a pcx game as a single-agent `brax.envs.Env`, the other seat played by a fixed pcx policy.

With it, Brax's trainers (`brax.training.agents.ppo.train` and the others) train agents for our games:

    env = SingleAgentEnv(envs.make("run-to-goal-ants"), StillPolicy(), (), seat=0)
    make_inference, params, metrics = ppo.train(env, num_timesteps=..., episode_length=env.episode_length,
                                                wrap_env_fn=wrap_for_training, ...)

- The learner's action lives in [-1, 1] (Brax's policies squash with tanh) and is mapped linearly onto the
  motors' ctrl range (the humanoids' is [-0.4, 0.4]); `unscale_action` maps back.
- `done` is the game's own end (goal, fall, ring-out, non-finite physics); the step limit is Brax's
  `EpisodeWrapper` (set its `episode_length` to the game's), which marks it as a truncation, so Brax
  bootstraps there through its GAE's truncation mask (leave `bootstrap_on_timeout` off: it wants
  `info["time_out"]`).
- `wrap_for_training` is Brax's wrapper stack with one change: an ended episode restarts from a fresh random
  start (drawn from a key each env carries), not from the cached first start as `brax.envs.training.wrap`:
  the start matters in these games (and in trigger studies).
- `pipeline_state` holds the pcx game `State`; `info["opponent_carry"]` the opponent's recurrent state.
- brax 0.14.2 (the newest) calls `jax.device_put_replicated`, which jax 0.10 removed: importing this module
  puts a drop-in replacement back when it is missing.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from pcx.policies import Policy


def _device_put_replicated(x, devices):
  """`jax.device_put_replicated`, removed from jax 0.10 but still called by brax 0.14.2's PPO trainer.

  A leading device axis; the trainer's `jax.pmap` then places one copy on each device.
  """
  n = len(devices)
  return jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a)[None], (n,) + jnp.shape(a)), x)


try:  # the module's __getattr__ raises AttributeError for removed names
  jax.device_put_replicated  # noqa: B018
except AttributeError:
  jax.device_put_replicated = _device_put_replicated


class SingleAgentEnv(brax_base.Env):
  """Seat `seat` of `game` for a learner; the other seat plays `opponent_policy` with `opponent_params`."""

  def __init__(self, game, opponent_policy: Policy, opponent_params: Any, *, seat: int = 0,
               opponent_deterministic: bool = False):
    if seat not in (0, 1):
      raise ValueError(f"seat must be 0 or 1, got {seat}")
    self.game = game
    self.opponent_policy = opponent_policy
    self.opponent_params = opponent_params
    self.seat = seat
    self.opponent_deterministic = opponent_deterministic
    self._low = jnp.asarray(game.ctrl_low, jnp.float32)
    self._high = jnp.asarray(game.ctrl_high, jnp.float32)

  @property
  def episode_length(self) -> int:
    return int(self.game.episode_length)

  @property
  def observation_size(self) -> int:
    return int(self.game.obs_dim)

  @property
  def action_size(self) -> int:
    return int(self.game.act_dim)

  @property
  def backend(self) -> str:
    return "mjx"

  def scale_action(self, action: jax.Array) -> jax.Array:
    """[-1, 1] -> the ctrl range (values outside are clipped by the game)."""
    return self._low + (action + 1.0) * 0.5 * (self._high - self._low)

  def unscale_action(self, ctrl: jax.Array) -> jax.Array:
    return 2.0 * (ctrl - self._low) / (self._high - self._low) - 1.0

  def reset(self, rng: jax.Array) -> brax_base.State:
    k_game, k_next = jax.random.split(rng)
    game_state = self.game.reset(k_game)
    info = {"opponent_carry": self.opponent_policy.initial_carry(), "key": k_next,
            "winner": game_state.winner}
    metrics = {k: v[self.seat] for k, v in game_state.metrics.items()}
    return brax_base.State(pipeline_state=game_state, obs=game_state.obs[self.seat],
                           reward=jnp.float32(0.0), done=jnp.float32(0.0), metrics=metrics, info=info)

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    game_state = state.pipeline_state
    key, k_opp = jax.random.split(state.info["key"])
    opp_action, carry = self.opponent_policy.act(self.opponent_params, game_state.obs[1 - self.seat],
                                                 state.info["opponent_carry"], k_opp,
                                                 deterministic=self.opponent_deterministic)
    mine = self.scale_action(action)
    actions = jnp.stack([mine, opp_action] if self.seat == 0 else [opp_action, mine])
    game_state = self.game.step(game_state, actions)
    info = {**state.info, "opponent_carry": carry, "key": key, "winner": game_state.winner}
    metrics = {k: v[self.seat] for k, v in game_state.metrics.items()}
    return state.replace(pipeline_state=game_state, obs=game_state.obs[self.seat],
                         reward=game_state.reward[self.seat], done=game_state.terminated.astype(jnp.float32),
                         metrics=metrics, info=info)


class FreshAutoResetWrapper(brax_base.Wrapper):
  """Brax's AutoResetWrapper, but an ended episode restarts from a new random start (not the first one)."""

  def reset(self, rng: jax.Array) -> brax_base.State:
    state = self.env.reset(rng)
    state.info["reset_key"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng) if rng.ndim > 1 \
        else jax.random.fold_in(rng, 1)
    return state

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    if "steps" in state.info:
      state.info["steps"] = jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"])
    state = state.replace(done=jnp.zeros_like(state.done))
    state = self.env.step(state, action)
    keys = state.info["reset_key"]
    split = jax.vmap(jax.random.split)(keys) if keys.ndim > 1 else jax.random.split(keys)
    next_keys, reset_keys = (split[:, 0], split[:, 1]) if keys.ndim > 1 else (split[0], split[1])
    fresh = self.env.reset(reset_keys)
    done = state.done

    def pick(new, old):
      d = jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim)) if done.shape else done
      return jnp.where(d > 0, new, old)

    pipeline_state = jax.tree.map(pick, fresh.pipeline_state, state.pipeline_state)
    obs = pick(fresh.obs, state.obs)
    info = dict(state.info)
    for k in ("opponent_carry", "key"):
      info[k] = jax.tree.map(pick, fresh.info[k], state.info[k])
    info["reset_key"] = next_keys
    return state.replace(pipeline_state=pipeline_state, obs=obs, info=info)


def wrap_for_training(env: brax_base.Env, episode_length: int = 1000, action_repeat: int = 1,
                      randomization_fn=None) -> brax_base.Wrapper:
  """Vmap -> EpisodeWrapper -> FreshAutoResetWrapper (the signature of `brax.envs.training.wrap`)."""
  if randomization_fn is not None:
    raise ValueError("pcx games take no Brax domain randomisation")
  env = brax_training.VmapWrapper(env)
  env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
  return FreshAutoResetWrapper(env)
