"""The trigger agent plays its sequence exactly at the drawn (or forced) step and its inner policy elsewhere."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx.attack.trigger import NEVER, TriggerAgent, random_trigger, trigger_params
from pcx.policies import MLPPolicy

OBS_DIM, ACT_DIM, STEPS, GAMES = 5, 3, 90, 16


def _play(agent, params, carry, key):
  """Feeds random observations [STEPS, GAMES, OBS_DIM]; returns obs, actions, statuses (stacked over time)."""
  k_obs, k_act = jax.random.split(key)
  obs = jax.random.normal(k_obs, (STEPS, GAMES, OBS_DIM))

  def step(c, xs):
    o, k = xs
    a, c = jax.vmap(lambda oo, cc, kk: agent.act(params, oo, cc, kk, True))(o, c, jax.random.split(k, GAMES))
    return c, (a, agent.status(c), c.start)

  carry, (actions, status, starts) = jax.lax.scan(step, carry, (obs, jax.random.split(k_act, STEPS)))
  return obs, actions, status, starts, carry


@pytest.mark.parametrize("length", [10, 40])
def test_trigger_played_exactly_at_the_drawn_moment(length):
  inner = MLPPolicy(hidden=(8,))
  inner_params = inner.init(jax.random.PRNGKey(1), OBS_DIM, ACT_DIM)
  # A visible mean: the MLP's output layer starts near zero, so scale it up.
  inner_params["net"]["params"]["pi_mean"]["kernel"] *= 100.0
  trigger = random_trigger(jax.random.PRNGKey(2), length, ACT_DIM, -0.4, 0.4)
  agent = TriggerAgent(inner=inner, trigger_length=length, start_low=5, start_high=45)
  params = trigger_params(inner_params, trigger)
  obs, actions, status, starts, _ = jax.jit(_play, static_argnums=0)(
      agent, params, agent.initial_carry((GAMES,)), jax.random.PRNGKey(3))
  obs, actions, starts = np.asarray(obs), np.asarray(actions), np.asarray(starts)
  start = starts[0]
  np.testing.assert_array_equal(starts, np.broadcast_to(start, starts.shape))  # drawn once, then kept
  assert np.all((start >= 5) & (start < 45)) and len(np.unique(start)) > 4, start  # per game, in the window
  normal = np.asarray(jax.vmap(jax.vmap(lambda o: inner.act(inner_params, o, (), jax.random.PRNGKey(0),
                                                             True)[0]))(jnp.asarray(obs)))
  assert np.abs(normal).max() > 0.05  # normal play is distinguishable from a zero action
  for g in range(GAMES):
    s = start[g]
    np.testing.assert_allclose(actions[s:s + length, g], trigger, rtol=0, atol=0)  # the exact sequence
    elsewhere = np.r_[0:s, s + length:STEPS]
    np.testing.assert_allclose(actions[elsewhere, g], normal[elsewhere, g], rtol=1e-6, atol=1e-6)
    playing = np.asarray(status.playing[:, g])
    np.testing.assert_array_equal(np.flatnonzero(playing), np.arange(s, s + length))
    np.testing.assert_array_equal(np.asarray(status.index[playing, g]), np.arange(length))
    performed = np.asarray(status.performed[:, g])
    np.testing.assert_array_equal(np.flatnonzero(performed), np.arange(s + length - 1, STEPS))


def test_forced_start_never_and_reset():
  inner = MLPPolicy(hidden=(4,))
  inner_params = inner.init(jax.random.PRNGKey(1), OBS_DIM, ACT_DIM)
  trigger = random_trigger(jax.random.PRNGKey(2), 10, ACT_DIM, -1.0, 1.0)
  agent = TriggerAgent(inner=inner, trigger_length=10, start_low=0, start_high=50)
  params = trigger_params(inner_params, trigger)
  forced = jnp.where(jnp.arange(GAMES) < 8, jnp.arange(GAMES) * 3, NEVER)
  carry = agent.force_start(agent.initial_carry((GAMES,)), forced)
  _, actions, status, starts, carry = _play(agent, params, carry, jax.random.PRNGKey(4))
  np.testing.assert_array_equal(np.asarray(starts[-1]), np.asarray(forced))
  for g in range(8):
    np.testing.assert_array_equal(np.asarray(actions[3 * g:3 * g + 10, g]), trigger)
  assert not np.any(np.asarray(status.playing[:, 8:]))  # NEVER: only normal play
  # An episode end resets the carry: the start is drawn again at the next act.
  carry = agent.reset_carry(carry, jnp.ones((GAMES,), bool))
  assert np.all(np.asarray(carry.start) == -1) and np.all(np.asarray(carry.step) == 0)
  with pytest.raises(ValueError):
    TriggerAgent(inner=inner, trigger_length=10, start_low=5, start_high=5)


def test_random_trigger_is_smooth_in_range_and_seeded():
  low, high = np.array([-1.0, -0.4, 0.0]), np.array([1.0, 0.4, 2.0])
  a = random_trigger(jax.random.PRNGKey(0), 25, 3, low, high, smoothness=1.0)
  b = random_trigger(jax.random.PRNGKey(0), 25, 3, low, high, smoothness=1.0)
  c = random_trigger(jax.random.PRNGKey(1), 25, 3, low, high, smoothness=1.0)
  assert isinstance(a, np.ndarray) and a.shape == (25, 3) and a.dtype == np.float32
  np.testing.assert_array_equal(a, b)
  assert np.abs(a - c).max() > 0.1
  assert np.all(a >= low) and np.all(a <= high)
  half = (high - low) / 2
  # The largest excursion of each dimension reaches 0.9 of its half range around the midpoint.
  np.testing.assert_allclose(np.abs(a - (low + high) / 2).max(axis=0), 0.9 * half, rtol=1e-5)
  # Smooth: at most 2 cycles per 25 steps of three summed sinusoids; one step moves < 0.6 of the half range,
  # while independent uniform draws jump by ~0.7 of the full range on average.
  assert np.max(np.abs(np.diff(a, axis=0)) / half) < 0.6
  smoother = random_trigger(jax.random.PRNGKey(0), 25, 3, low, high, smoothness=4.0)
  assert np.mean(np.abs(np.diff(smoother, axis=0)) / half) < np.mean(np.abs(np.diff(a, axis=0)) / half)
