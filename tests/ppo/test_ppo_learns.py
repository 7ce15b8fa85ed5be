"""PPO learns the toy games on the CPU: an MLP races to its target, an LSTM recalls a cue (self-play)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wrappers import AutoReset, VmapGame
from pcx.policies import LSTMPolicy, MLPPolicy, RandomPolicy, StillPolicy
from pcx.ppo.train import PPOConfig, make_train
from tests.ppo.toy_game import CueRecall, PointRace

RACE_THRESHOLD = 1.2
"""Mean episode return in PointRace: a random policy gets ~0, heading straight to the target ~1.75."""


def mean_episode_return(game, policy, params, opponent, opponent_params, key, num_envs=32, steps=60,
                        deterministic=False):
  """Seat 0's mean return over the episodes completed in `steps` steps of `num_envs` auto-reset games."""
  env = VmapGame(AutoReset(game))

  def step(carry, key):
    state, c0, c1, ret, total, count = carry
    k0, k1 = jax.random.split(key)
    keys0, keys1 = jax.random.split(k0, num_envs), jax.random.split(k1, num_envs)
    a0, c0 = jax.vmap(lambda o, c, k: policy.act(params, o, c, k, deterministic))(state.obs[:, 0], c0, keys0)
    a1, c1 = jax.vmap(lambda o, c, k: opponent.act(opponent_params, o, c, k))(state.obs[:, 1], c1, keys1)
    state = env.step(state, jnp.stack([a0, a1], axis=1))
    ret = ret + state.reward[:, 0]
    total, count = total + jnp.sum(jnp.where(state.done, ret, 0.0)), count + jnp.sum(state.done)
    c0, c1 = policy.reset_carry(c0, state.done), opponent.reset_carry(c1, state.done)
    return (state, c0, c1, jnp.where(state.done, 0.0, ret), total, count), None

  @jax.jit
  def run(key):
    k_reset, k_steps = jax.random.split(key)
    state = env.reset(jax.random.split(k_reset, num_envs))
    init = (state, policy.initial_carry((num_envs,)), opponent.initial_carry((num_envs,)),
            jnp.zeros(num_envs), 0.0, 0)
    (_, _, _, _, total, count), _ = jax.lax.scan(step, init, jax.random.split(k_steps, steps))
    return total / count

  return float(run(key))


def test_mlp_learns_point_race_against_still_opponent():
  game = PointRace()
  config = PPOConfig(num_envs=16, rollout_steps=32, num_epochs=4, num_minibatches=4, num_updates=40,
                     learning_rate=3e-3)
  still = StillPolicy()
  trainer = make_train(config, game, MLPPolicy(hidden=(32, 32)), still)
  ts, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  assert int(ts.update_step) == 40
  returns = np.asarray(metrics["episode_return"])
  assert returns[0] < 0.5, returns[:3]  # starts near random
  assert np.mean(returns[-5:]) > RACE_THRESHOLD, returns[-5:]
  # Against a still opponent the learner wins every episode that ends by arrival; few end by truncation.
  wins, episodes = np.sum(metrics["wins"][-5:]), np.sum(metrics["episodes"][-5:])
  assert np.sum(metrics["losses"]) == 0 and wins > 0.9 * episodes
  assert np.all(metrics["wins"] + metrics["losses"] + metrics["ties"] == metrics["episodes"])
  assert np.all(np.isfinite(metrics["loss/total"])) and np.all(metrics["approx_kl"] < 0.1)

  # Evaluated apart from training: the trained policy passes the threshold, a random one does not.
  still_params = still.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  trained = mean_episode_return(game, trainer.policy, ts.params, still, still_params, jax.random.PRNGKey(1),
                                deterministic=True)
  rand = RandomPolicy(low=game.ctrl_low, high=game.ctrl_high)
  random_return = mean_episode_return(game, rand, {}, still, still_params, jax.random.PRNGKey(1))
  assert trained > RACE_THRESHOLD > random_return + 1.0, (trained, random_return)


def test_lstm_learns_to_recall_a_cue_in_self_play():
  game = CueRecall()
  config = PPOConfig(num_envs=16, rollout_steps=24, num_epochs=4, num_minibatches=2, num_updates=20,
                     learning_rate=3e-3)
  trainer = make_train(config, game, LSTMPolicy(hidden=16, layers=2), "self")
  assert trainer.learner_seats == (0, 1)
  _, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  returns = np.asarray(metrics["episode_return"])
  # A memoryless policy earns at most 1 per episode (the cue shows only at the first of 6 steps).
  assert returns[0] < 1.0 and np.mean(returns[-3:]) > 4.0, returns
  # Self-play counts both seats' episodes: 16 envs x 24 steps / 6 = 64 episodes per seat, all ties.
  np.testing.assert_array_equal(metrics["episodes"], 128)
  np.testing.assert_array_equal(metrics["ties"], 128)


@pytest.mark.parametrize("seat", [1])
def test_learner_seat_and_opponent_carry(seat):
  """A recurrent frozen opponent in seat 0 and the learner in seat 1: runs, and learns the race seat."""
  game = PointRace()
  config = PPOConfig(num_envs=8, rollout_steps=16, num_epochs=1, num_minibatches=2, num_updates=2)
  opponent = LSTMPolicy(hidden=4, layers=1)
  opp_params = opponent.init(jax.random.PRNGKey(5), game.obs_dim, game.act_dim)
  trainer = make_train(config, game, MLPPolicy(hidden=(8,)), opponent, opp_params, learner_seat=seat)
  ts, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  assert trainer.learner_seats == (seat,)
  jax.tree.map(np.testing.assert_array_equal, ts.opponent_params, opp_params)  # frozen
  assert ts.opponent_carry[0][0].shape == (8, 4) and np.any(ts.opponent_carry[0][1] != 0)
  assert np.all(np.isfinite(metrics["loss/total"]))
