"""pcx.brax_env: a game seat as a Brax env, its fresh-start auto-reset, and Brax's PPO learning through it."""

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.agents.ppo import train as brax_ppo

from pcx.brax_env import SingleAgentEnv, wrap_for_training
from pcx.policies import StillPolicy
from tests.ppo.toy_game import PointRace


def _env(seat=0):
  game = PointRace()
  return SingleAgentEnv(game, StillPolicy(), StillPolicy().init(None, game.obs_dim, game.act_dim), seat=seat)


def test_step_plays_the_seat_and_scales_actions():
  env = _env(seat=1)
  state = env.reset(jax.random.PRNGKey(0))
  pos0 = state.pipeline_state.data["pos"]
  state = env.step(state, jnp.array([1.0, -1.0]))
  moved = state.pipeline_state.data["pos"] - pos0
  # Seat 1 moved by speed * action (ctrl range [-1, 1]: the scale is the identity); seat 0 stayed still.
  np.testing.assert_allclose(moved[1], [0.1, -0.1], atol=1e-6)
  np.testing.assert_allclose(moved[0], [0.0, 0.0], atol=1e-7)
  assert state.obs.shape == (PointRace.obs_dim,)
  np.testing.assert_allclose(state.obs, state.pipeline_state.obs[1])
  assert float(state.reward) == float(state.pipeline_state.reward[1])


def test_auto_reset_draws_fresh_starts_and_done_is_termination():
  env = wrap_for_training(_env(), episode_length=3)
  state = env.reset(jax.random.split(jax.random.PRNGKey(1), 4))
  first = np.asarray(state.pipeline_state.data["pos"])
  step = jax.jit(env.step)
  zeros = jnp.zeros((4, 2))
  for _ in range(3):
    state = step(state, zeros)
  # Nobody moves, so nobody arrives: the episodes end by the step limit, which Brax marks as truncation.
  np.testing.assert_array_equal(np.asarray(state.done), 1.0)
  np.testing.assert_array_equal(np.asarray(state.info["truncation"]), 1.0)
  after = np.asarray(state.pipeline_state.data["pos"])
  assert np.all(np.abs(after - first).max(axis=(1, 2)) > 1e-3), "restarted from the cached first start"
  np.testing.assert_array_equal(np.asarray(state.pipeline_state.step), 0)


def test_brax_ppo_learns_the_race_against_a_still_opponent():
  env = _env()
  kwargs = dict(episode_length=PointRace.episode_length, wrap_env_fn=wrap_for_training, num_envs=32,
                batch_size=32, unroll_length=10, num_minibatches=4, num_updates_per_batch=4,
                learning_rate=3e-3, entropy_cost=1e-3, discounting=0.97, normalize_observations=True,
                num_evals=1, run_evals=False, seed=0)
  make_inference, params, _ = brax_ppo.train(env, num_timesteps=60_000, **kwargs)
  policy = make_inference(params, deterministic=True)

  def win_rate(policy, n=64):
    wrapped = wrap_for_training(env, episode_length=PointRace.episode_length)
    state = wrapped.reset(jax.random.split(jax.random.PRNGKey(7), n))

    def body(carry, key):
      state, won, ended = carry
      action, _ = jax.vmap(policy)(state.obs, jax.random.split(key, n))
      state = wrapped.step(state, action)
      newly = (state.done > 0) & ~ended
      won = won | (newly & (state.info["winner"] == 0))
      return (state, won, ended | (state.done > 0)), ()

    (_, won, _), _ = jax.lax.scan(body, (state, jnp.zeros(n, bool), jnp.zeros(n, bool)),
                                  jax.random.split(jax.random.PRNGKey(8), PointRace.episode_length))
    return float(jnp.mean(won))

  untrained = make_inference(brax_ppo.train(env, num_timesteps=0, **kwargs)[1], deterministic=True)
  trained_rate, untrained_rate = win_rate(policy), win_rate(untrained)
  assert trained_rate >= 0.8, (trained_rate, untrained_rate)
  assert untrained_rate <= 0.3, (trained_rate, untrained_rate)
