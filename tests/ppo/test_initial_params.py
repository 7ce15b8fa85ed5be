"""make_train's `initial_params`: PPO starts from given params, everything else as a fresh run."""

import jax
import numpy as np
import pytest

from pcx.policies import MLPPolicy, RandomPolicy
from pcx.ppo.train import make_train
from tests.ppo.test_ppo_seeds import TINY
from tests.ppo.toy_game import PointRace


def test_initial_params_replace_policy_init_and_nothing_else():
  game = PointRace()
  policy = MLPPolicy(hidden=(16, 16))
  opponent = RandomPolicy(low=game.ctrl_low, high=game.ctrl_high)
  start = policy.init(jax.random.PRNGKey(5), game.obs_dim, game.act_dim)
  start = {**start, "obs_norm": {**start["obs_norm"], "mean": start["obs_norm"]["mean"] + 0.25}}
  fresh = make_train(TINY, game, policy, opponent)
  given = make_train(TINY, game, policy, opponent, initial_params=start)
  key = jax.random.PRNGKey(3)
  ts_fresh, ts_given = fresh.init(key), given.init(key)
  jax.tree.map(np.testing.assert_array_equal, ts_given.params, start)
  assert not np.allclose(ts_fresh.params["obs_norm"]["mean"], start["obs_norm"]["mean"])
  # Envs, carries, opponent, key and optimiser state are those of the fresh run.
  for name in ("env_state", "opponent_params", "key", "episode_return", "opt_state"):
    jax.tree.map(np.testing.assert_array_equal, getattr(ts_given, name), getattr(ts_fresh, name))
  # And the run learns from there: its first update moves the given params.
  ts, _ = jax.jit(given.update)(ts_given)
  assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(ts.params["net"]),
                                                   jax.tree.leaves(start["net"])))


def test_initial_params_of_another_shape_are_refused():
  game = PointRace()
  policy = MLPPolicy(hidden=(16, 16))
  other = MLPPolicy(hidden=(8,)).init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  with pytest.raises(ValueError, match="initial params"):
    make_train(TINY, game, policy, "self", initial_params=other)
