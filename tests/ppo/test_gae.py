"""GAE against a plain Python loop, with terminations and truncations in the sequence."""

import jax
import numpy as np
import pytest

from pcx.ppo.gae import compute_gae


def gae_oracle(rewards, values, next_values, terminated, truncated, gamma, lam):
  """Per column, backwards: a termination does not bootstrap, a truncation bootstraps; both cut the trace."""
  T, N = rewards.shape
  adv = np.zeros((T, N))
  for n in range(N):
    running = 0.0
    for t in reversed(range(T)):
      if terminated[t, n]:
        delta = rewards[t, n] - values[t, n]
        running = delta
      elif truncated[t, n]:
        delta = rewards[t, n] + gamma * next_values[t, n] - values[t, n]
        running = delta
      else:
        delta = rewards[t, n] + gamma * next_values[t, n] - values[t, n]
        running = delta + gamma * lam * running
      adv[t, n] = running
  return adv, adv + values


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_python_loop(seed):
  rng = np.random.default_rng(seed)
  T, N = 17, 5
  rewards = rng.normal(size=(T, N)).astype(np.float32)
  values = rng.normal(size=(T, N)).astype(np.float32)
  next_values = rng.normal(size=(T, N)).astype(np.float32)
  terminated = rng.random((T, N)) < 0.15
  truncated = (rng.random((T, N)) < 0.15) & ~terminated
  terminated[3, 0], truncated[8, 0] = True, True  # both kinds surely occur
  gamma, lam = 0.97, 0.9
  adv, ret = jax.jit(compute_gae)(rewards, values, next_values, terminated, truncated, gamma, lam)
  adv_ref, ret_ref = gae_oracle(rewards, values, next_values, terminated, truncated, gamma, lam)
  np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(ret, ret_ref, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_and_termination_does_not():
  # Three steps of one env; step 1 ends the episode. Only next_values[1] differs between the two cases.
  rewards = np.array([[1.0], [2.0], [3.0]], np.float32)
  values = np.array([[0.5], [0.25], [0.0]], np.float32)
  next_values = np.array([[0.25], [10.0], [0.0]], np.float32)
  ended = np.array([[False], [True], [False]])
  none = np.zeros_like(ended)
  gamma, lam = 0.9, 0.5
  adv_trunc, _ = compute_gae(rewards, values, next_values, none, ended, gamma, lam)
  adv_term, _ = compute_gae(rewards, values, next_values, ended, none, gamma, lam)
  # Step 1: truncated -> 2 + 0.9 * 10 - 0.25 = 10.75; terminated -> 2 - 0.25 = 1.75.
  np.testing.assert_allclose(adv_trunc[1, 0], 10.75, rtol=1e-6)
  np.testing.assert_allclose(adv_term[1, 0], 1.75, rtol=1e-6)
  # Step 0 sees step 1 through the trace: delta0 = 1 + 0.9 * 0.25 - 0.5 = 0.725; + 0.45 * A1.
  np.testing.assert_allclose(adv_trunc[0, 0], 0.725 + 0.45 * 10.75, rtol=1e-6)
  np.testing.assert_allclose(adv_term[0, 0], 0.725 + 0.45 * 1.75, rtol=1e-6)
  # Step 2 starts a new episode: nothing of it leaks into step 1.
  np.testing.assert_allclose(adv_trunc[2, 0], 3.0, rtol=1e-6)
