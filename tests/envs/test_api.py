"""API conformance of every registered game, on small CPU batches."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

SIZES = {
    "run-to-goal-ants": (122, 8),
    "sumo-ants": (137, 8),
    "run-to-goal-humans": (380, 17),
    "you-shall-not-pass-humans": (380, 17),
    "sumo-humans": (395, 17),
}
BATCH = 4


SLOW_HERE = ("sumo-ants", "run-to-goal-humans", "you-shall-not-pass-humans", "sumo-humans")
"""Slow here (each a batched compile of 2-7 min on the CPU, besides the unbatched one the game's own test file
compiles): tests/envs/test_ant_games.py and test_humanoid_games.py cover their rules and finite physics in the
default run (the humanoids' file also their shapes and pytree stability), and run-to-goal-ants covers the
batching, the start randomisation and a step fed its own output."""


@pytest.fixture(scope="module", params=[pytest.param(name, marks=pytest.mark.slow) if name in SLOW_HERE
                                        else name for name in envs.ALL_ENVS])
def game_fns(request):
  game = envs.make(request.param)
  chex.clear_trace_counter()  # the counter is keyed by function; these are new for each game

  # Each traces once: a second trace (a step fed its own output with other dtypes or shapes) fails the test.
  @chex.assert_max_traces(n=1)
  def reset_one(key):
    return game.reset(key)

  @chex.assert_max_traces(n=1)
  def step_one(state, actions):
    return game.step(state, actions)

  reset = jax.jit(jax.vmap(reset_one))
  step = jax.jit(jax.vmap(step_one))
  return game, reset, step


def _random_actions(game, key):
  return jax.random.uniform(key, (BATCH, 2, game.act_dim), minval=game.ctrl_low, maxval=game.ctrl_high)


def test_registry_lists_all_five_games():
  assert set(envs.ALL_ENVS) == set(SIZES) == set(envs.registry())
  assert all(issubclass(cls, envs.Game) for cls in envs.registry().values())
  with pytest.raises(envs.UnknownGameError, match="unknown game 'pong'"):
    envs.make("pong")


def test_sizes_structure_and_finite_random_rollout(game_fns):
  game, reset, step = game_fns
  obs_dim, act_dim = SIZES[game.name]
  assert (game.obs_dim, game.act_dim) == (obs_dim, act_dim)
  state = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
  assert state.obs.shape == (BATCH, 2, obs_dim)
  reset_structure = jax.tree.structure(state)
  key = jax.random.PRNGKey(1)
  for _ in range(50):
    key, k = jax.random.split(key)
    state = step(state, _random_actions(game, k))
    assert jax.tree.structure(state) == reset_structure
    assert bool(jnp.all(jnp.isfinite(state.obs))), f"{game.name}: non-finite observation"
    assert bool(jnp.all(jnp.isfinite(state.reward)))
    assert not bool(jnp.any(state.info["nonfinite"])), f"{game.name}: physics went non-finite"
  assert state.obs.dtype == jnp.float32 and state.reward.shape == (BATCH, 2)
  assert set(state.metrics) >= {"reward/move", "reward/goal"}
  assert bool(jnp.all(state.step == 50))


def test_batched_env_does_not_depend_on_its_neighbours(game_fns):
  """Env i of a batch gives the same trajectory whatever the other envs of the batch are."""
  game, reset, step = game_fns
  keys = jax.random.split(jax.random.PRNGKey(3), 2 * BATCH)
  batch_a = keys[:BATCH]
  batch_b = jnp.concatenate([keys[2:3], keys[BATCH:2 * BATCH - 1]])  # env 2 of batch a is env 0 of b
  sa, sb = reset(batch_a), reset(batch_b)
  act_key = jax.random.PRNGKey(4)
  for _ in range(10):
    act_key, k = jax.random.split(act_key)
    acts = _random_actions(game, k)
    acts_b = acts.at[0].set(acts[2])
    sa, sb = step(sa, acts), step(sb, acts_b)
  np.testing.assert_array_equal(np.asarray(sa.obs[2]), np.asarray(sb.obs[0]))
  np.testing.assert_array_equal(np.asarray(sa.reward[2]), np.asarray(sb.reward[0]))
  # And different keys give different games.
  assert not np.allclose(np.asarray(sa.obs[1]), np.asarray(sa.obs[2]))


def test_reset_randomises_start(game_fns):
  _, reset, _ = game_fns
  state = reset(jax.random.split(jax.random.PRNGKey(5), BATCH))
  qpos = np.asarray(state.data.qpos)
  assert np.ptp(qpos, axis=0).max() > 0.01
  again = reset(jax.random.split(jax.random.PRNGKey(5), BATCH))
  np.testing.assert_array_equal(qpos, np.asarray(again.data.qpos))  # reset is a pure function of the key
