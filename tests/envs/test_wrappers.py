"""Episode limit, auto-reset and batching, on a cheap analytic game with the same API."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wrappers import AutoReset, EpisodeLimit, VmapGame
from tests.ppo.toy_game import PointRace


def test_episode_limit_truncates_without_a_result():
  game = EpisodeLimit(PointRace(), 5)
  state = game.reset(jax.random.PRNGKey(0))
  step = jax.jit(game.step)
  for t in range(1, 6):
    state = step(state, jnp.zeros((2, 2)))  # nobody moves, nobody arrives
    assert bool(state.truncated) == (t == 5)
    assert not bool(state.terminated)
  with pytest.raises(ValueError):
    EpisodeLimit(PointRace(), 0)


def test_auto_reset_starts_a_fresh_random_game_and_keeps_the_final_observation():
  game = AutoReset(EpisodeLimit(PointRace(), 3))
  state = game.reset(jax.random.PRNGKey(1))
  step = jax.jit(game.step)
  starts = [np.asarray(state.data["pos"])]
  for t in range(1, 10):
    before = np.asarray(state.obs)
    state = step(state, jnp.full((2, 2), 0.3))
    if t % 3 == 0:  # the episode ended on this step
      assert bool(state.truncated)
      assert int(state.step) == 0  # the new game has started
      moved = before[:, :2] + 0.3 * PointRace.speed  # where the players were heading before the reset
      np.testing.assert_allclose(np.asarray(state.info["final_obs"])[:, :2], moved, atol=1e-5)
      starts.append(np.asarray(state.data["pos"]))
    else:
      assert not bool(state.done)
      np.testing.assert_array_equal(np.asarray(state.info["final_obs"]), np.asarray(state.obs))
  # Every reset drew a new start.
  assert len(starts) == 4
  assert all(not np.allclose(a, b) for a, b in itertools.pairwise(starts))


def test_vmap_game_runs_independent_games():
  game = VmapGame(PointRace())
  keys = jax.random.split(jax.random.PRNGKey(2), 3)
  state = game.reset(keys)
  actions = jnp.stack([jnp.zeros((2, 2)), jnp.ones((2, 2)), -jnp.ones((2, 2))])
  state = jax.jit(game.step)(state, actions)
  alone = PointRace().step(PointRace().reset(keys[1]), actions[1])
  np.testing.assert_allclose(np.asarray(state.obs[1]), np.asarray(alone.obs), rtol=1e-6)
