"""The PPO loss against numbers worked out by hand (numpy) for a 3-sample batch."""

import numpy as np
import pytest

from pcx.ppo.loss import ppo_loss

# Sample 0: ratio e^0.5 = 1.649 > 1.2 with A > 0 (clipped); sample 1: ratio e^-0.5 = 0.607 < 0.8 with A < 0
# (clipped); sample 2: ratio 1.
LOG_PROB = np.array([-1.0, -2.0, -0.5], np.float32)
OLD_LOG_PROB = np.array([-1.5, -1.5, -0.5], np.float32)
ADV = np.array([2.0, -1.0, 0.5], np.float32)
VALUE = np.array([1.0, 0.0, 2.0], np.float32)
OLD_VALUE = np.array([0.5, 0.1, 2.0], np.float32)
RETURNS = np.array([2.0, -1.0, 1.0], np.float32)
ENTROPY = np.array([1.5, 1.5, 1.5], np.float32)


def test_ppo_loss_unnormalised_by_hand():
  loss, m = ppo_loss(LOG_PROB, OLD_LOG_PROB, ADV, VALUE, OLD_VALUE, RETURNS, ENTROPY, clip_eps=0.2,
                     vf_coef=0.5, ent_coef=0.01, clip_value=True, normalize_advantages=False)
  r0, r1 = np.exp(0.5), np.exp(-0.5)
  # min(r A, clip(r) A): sample 0 -> min(1.649 * 2, 1.2 * 2) = 2.4; sample 1 -> min(-0.607, -0.8) = -0.8;
  # sample 2 -> 0.5.
  surrogate = np.array([min(r0 * 2.0, 1.2 * 2.0), min(r1 * -1.0, 0.8 * -1.0), 0.5])
  np.testing.assert_allclose(surrogate, [2.4, -0.8, 0.5], rtol=1e-6)
  policy_loss = -surrogate.mean()
  # Values: sample 0 moves 0.5 -> 1.0, clipped to 0.7: max((1-2)^2, (0.7-2)^2) = 1.69;
  # sample 1 moves 0.1 -> 0.0 (within 0.2): max(1, 1) = 1; sample 2 unchanged: 1.
  value_loss = 0.5 * np.mean([1.69, 1.0, 1.0])
  expected = policy_loss + 0.5 * value_loss - 0.01 * 1.5
  np.testing.assert_allclose(m["loss/policy"], policy_loss, rtol=1e-5)
  np.testing.assert_allclose(m["loss/value"], value_loss, rtol=1e-5)
  np.testing.assert_allclose(m["loss/entropy"], 1.5, rtol=1e-6)
  np.testing.assert_allclose(loss, expected, rtol=1e-5)
  np.testing.assert_allclose(m["loss/total"], expected, rtol=1e-5)
  kl = np.mean([r0 - 1 - 0.5, r1 - 1 + 0.5, 0.0])
  np.testing.assert_allclose(m["approx_kl"], kl, rtol=1e-5)
  np.testing.assert_allclose(m["clip_frac"], 2 / 3, rtol=1e-6)


def test_ppo_loss_normalised_advantages_no_value_clip_by_hand():
  loss, m = ppo_loss(LOG_PROB, OLD_LOG_PROB, ADV, VALUE, OLD_VALUE, RETURNS, ENTROPY, clip_eps=0.2,
                     vf_coef=0.25, ent_coef=0.0, clip_value=False, normalize_advantages=True)
  a = (ADV - ADV.mean()) / (ADV.std() + 1e-8)  # mean 0.5, population std sqrt(1.5)
  np.testing.assert_allclose(a, np.array([1.5, -1.5, 0.0]) / np.sqrt(1.5), rtol=1e-5)
  ratio = np.exp(LOG_PROB - OLD_LOG_PROB)
  surrogate = np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a)
  np.testing.assert_allclose(surrogate, [1.2 * a[0], 0.8 * a[1], 0.0], rtol=1e-5)
  value_loss = 0.5 * np.mean((VALUE - RETURNS) ** 2)  # (1 + 1 + 1) / 3 / 2
  np.testing.assert_allclose(value_loss, 0.5)
  np.testing.assert_allclose(loss, -surrogate.mean() + 0.25 * 0.5, rtol=1e-5)
  np.testing.assert_allclose(m["loss/value"], 0.5, rtol=1e-6)


@pytest.mark.parametrize("clip_value", [True, False])
def test_ppo_loss_gradient_is_zero_outside_the_clip(clip_value):
  import jax
  import jax.numpy as jnp

  # Ratio 1.5 > 1.2 with a positive advantage: the clipped branch wins, so log_prob gets no gradient.
  def f(lp):
    return ppo_loss(lp, jnp.zeros(1), jnp.ones(1), jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), jnp.zeros(1),
                    clip_value=clip_value, normalize_advantages=False)[0]

  assert float(jax.grad(f)(jnp.log(jnp.array([1.5])))[0]) == 0.0
  assert float(jax.grad(f)(jnp.log(jnp.array([1.1])))[0]) < 0.0
