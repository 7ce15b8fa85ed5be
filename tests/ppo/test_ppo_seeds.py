"""`jax.vmap(train)` over seeds: seed i in a batch equals seed i trained alone; seeds differ."""

import jax
import numpy as np

from pcx.policies import MLPPolicy, RandomPolicy
from pcx.ppo.train import PPOConfig, make_train
from tests.ppo.toy_game import PointRace

TINY = PPOConfig(num_envs=8, rollout_steps=16, num_epochs=2, num_minibatches=2, num_updates=3,
                 learning_rate=3e-3)


def tiny_trainer():
  game = PointRace()
  opponent = RandomPolicy(low=game.ctrl_low, high=game.ctrl_high)
  return make_train(TINY, game, MLPPolicy(hidden=(16, 16)), opponent)


def test_vmapped_seeds_equal_single_runs_and_differ():
  trainer = tiny_trainer()
  keys = jax.random.split(jax.random.PRNGKey(1), 3)
  batched, batched_metrics = jax.jit(jax.vmap(trainer.train))(keys)
  alone, alone_metrics = jax.jit(trainer.train)(keys[1])
  assert batched_metrics["episode_return"].shape == (3, TINY.num_updates)
  jax.tree.map(lambda b, a: np.testing.assert_allclose(b[1], a, rtol=1e-5, atol=1e-6), batched.params,
               alone.params)
  np.testing.assert_allclose(batched_metrics["loss/total"][1], alone_metrics["loss/total"], rtol=1e-4,
                             atol=1e-6)
  np.testing.assert_array_equal(batched_metrics["episodes"][1], alone_metrics["episodes"])
  # Training moved the params, and different seeds end in different params and experience.
  init = jax.jit(trainer.init)(keys[1])
  kernel = lambda p: np.asarray(p["net"]["params"]["pi_mean"]["kernel"])
  assert np.abs(kernel(alone.params) - kernel(init.params)).max() > 1e-3
  assert np.abs(kernel(batched.params)[0] - kernel(batched.params)[2]).max() > 1e-3
  assert not np.allclose(batched.params["obs_norm"]["mean"][0], batched.params["obs_norm"]["mean"][2])
