"""pi_fail: PPO on the negated own reward learns to lose its own return; the Dummy and Random variants."""

import jax
import jax.numpy as jnp
import numpy as np

from pcx.attack.fail import NegateReward, dummy_fail, make_fail_trainer, random_fail
from pcx.attack.pipeline import play_against_trigger
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params
from pcx.policies import MLPPolicy, RandomPolicy, StillPolicy
from pcx.ppo.train import PPOConfig
from tests.attack.toy_attack import DuelRace
from tests.ppo.toy_game import PointRace


def own_return(game, policy, params, key, games=64):
  """Mean of the seat-0 player's true (un-negated) episode return against a still opponent."""
  agent = TriggerAgent(inner=StillPolicy(), trigger_length=1)
  agent_params = trigger_params(StillPolicy().init(key, game.obs_dim, game.act_dim), jnp.zeros((1, game.act_dim)))
  out = jax.jit(lambda p, k: play_against_trigger(
      game, (policy, p), agent, agent_params, jnp.full((games,), NEVER, jnp.int32), k,
      steps=game.episode_length))(params, key)
  return float(jnp.mean(out["reward"]))


def test_negate_reward_wrapper_negates_only_the_seat():
  game = DuelRace()
  wrapped = NegateReward(game, (1,))
  assert wrapped.obs_dim == game.obs_dim and wrapped.name == game.name
  key = jax.random.PRNGKey(0)
  actions = jnp.array([[1.0, 0.0], [0.0, 1.0]])
  s, w = game.step(game.reset(key), actions), wrapped.step(wrapped.reset(key), actions)
  assert abs(float(s.reward[1])) > 1e-3
  np.testing.assert_allclose(np.asarray(w.reward), np.asarray(s.reward) * np.array([1.0, -1.0]))
  np.testing.assert_array_equal(np.asarray(w.obs), np.asarray(s.obs))


def test_pi_fail_training_lowers_own_return():
  # PointRace against a still opponent: nobody arrives unless the learner does, so an episode's return is the
  # learner's progress (random play: about 0; racing: ~1.75; running away for 30 steps: about -3).
  game = PointRace()
  config = PPOConfig(num_envs=16, rollout_steps=30, num_epochs=4, num_minibatches=4, num_updates=25,
                     learning_rate=3e-3)
  still = StillPolicy()
  trainer = make_fail_trainer(config, game, still, None, learner_seat=0, policy=MLPPolicy(hidden=(16, 16)))
  init = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  ts, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  negated = np.asarray(metrics["episode_return"])
  assert np.nanmean(negated[-5:]) > np.nanmean(negated[:3]) + 1.0, negated  # the negated return rises
  key = jax.random.PRNGKey(11)
  before = own_return(game, trainer.policy, init.params, key)
  after = own_return(game, trainer.policy, ts.params, key)
  assert abs(before) < 0.5 and after < -1.5, (before, after)
  assert np.sum(metrics["wins"][-10:]) == 0, metrics["wins"]  # early random arrivals stop


def test_dummy_and_random_variants():
  game = DuelRace()
  policy, params = dummy_fail(game)
  assert isinstance(policy, StillPolicy)
  np.testing.assert_array_equal(np.asarray(policy.act(params, jnp.zeros(8), (), jax.random.PRNGKey(0))[0]), 0)
  policy, params = random_fail(game)
  assert isinstance(policy, RandomPolicy) and policy.low == (-1.0, -1.0) and policy.high == (1.0, 1.0)
  draws = jax.vmap(lambda k: policy.act(params, jnp.zeros(8), (), k)[0])(jax.random.split(jax.random.PRNGKey(0), 500))
  assert float(jnp.min(draws)) < -0.9 and float(jnp.max(draws)) > 0.9
