"""The policy interface: normaliser, Gaussian helpers, MLP/LSTM/scripted policies, specs."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import policies
from pcx.policies import (
  FunctionPolicy,
  LSTMPolicy,
  MLPPolicy,
  RandomPolicy,
  StillPolicy,
  gaussian_entropy,
  gaussian_log_prob,
  init_obs_norm,
  normalize_obs,
  policy_from_spec,
  update_obs_norm,
)

OBS_DIM, ACT_DIM = 5, 3


def test_update_obs_norm_matches_numpy_over_batches():
  rng = np.random.default_rng(0)
  a = rng.normal(3.0, 2.0, size=(40, OBS_DIM)).astype(np.float32)
  b = rng.normal(-1.0, 0.5, size=(7, 4, OBS_DIM)).astype(np.float32)  # any leading axes are samples
  norm = update_obs_norm(update_obs_norm(init_obs_norm(OBS_DIM), a), b)
  both = np.concatenate([a, b.reshape(-1, OBS_DIM)])
  np.testing.assert_allclose(norm["mean"], both.mean(0), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(norm["var"], both.var(0), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(norm["count"], 68 + policies.OBS_NORM_INIT_COUNT, rtol=1e-6)


def test_normalize_obs_formula_and_clip():
  norm = {"mean": jnp.array([1.0, 0.0]), "var": jnp.array([4.0, 1e-6]), "count": jnp.float32(10)}
  out = normalize_obs(norm, jnp.array([[3.0, 1.0], [1.0, -1e-4]]))
  expected = [[(3 - 1) / math.sqrt(4 + 1e-8), 5.0], [0.0, -1e-4 / math.sqrt(1e-6 + 1e-8)]]
  np.testing.assert_allclose(out, expected, rtol=1e-4)


def test_gaussian_helpers_match_closed_form():
  mean, log_std, a = jnp.array([0.5, -1.0]), jnp.array([0.0, math.log(2.0)]), jnp.array([1.5, 0.0])
  # N(1.5; 0.5, 1) and N(0; -1, 4): -0.5 * z^2 - log sigma - 0.5 log 2pi with z = 1 and 0.5.
  expected = (-0.5 * 1.0 - 0.0 - 0.5 * math.log(2 * math.pi)) + (-0.5 * 0.25 - math.log(2.0)
                                                                  - 0.5 * math.log(2 * math.pi))
  np.testing.assert_allclose(gaussian_log_prob(mean, log_std, a), expected, rtol=1e-6)
  np.testing.assert_allclose(gaussian_entropy(log_std), 2 * 0.5 * (1 + math.log(2 * math.pi)) + math.log(2.0),
                             rtol=1e-6)


@pytest.fixture(scope="module")
def mlp_and_params():
  policy = MLPPolicy(hidden=(16, 16), init_log_std=-0.5)
  return policy, policy.init(jax.random.PRNGKey(0), OBS_DIM, ACT_DIM)


def test_mlp_act_samples_from_its_gaussian(mlp_and_params):
  policy, params = mlp_and_params
  obs = jnp.linspace(-1.0, 1.0, OBS_DIM)
  mean, log_std, value, carry = policy.apply(params, obs, policy.initial_carry())
  assert carry == () and value.shape == ()
  np.testing.assert_allclose(log_std, -0.5)
  det, _ = policy.act(params, obs, (), jax.random.PRNGKey(1), deterministic=True)
  np.testing.assert_array_equal(det, mean)
  keys = jax.random.split(jax.random.PRNGKey(2), 4000)
  samples, _ = jax.vmap(lambda k: policy.act(params, obs, (), k))(keys)
  np.testing.assert_allclose(samples.mean(0), mean, atol=0.05)
  np.testing.assert_allclose(samples.std(0), math.exp(-0.5), rtol=0.05)


def test_mlp_normalises_inside_params_and_vmaps(mlp_and_params):
  policy, params = mlp_and_params
  obs = jax.random.normal(jax.random.PRNGKey(3), (4, OBS_DIM))
  norm = {"mean": obs[0], "var": jnp.full((OBS_DIM,), 4.0), "count": jnp.float32(5)}
  shifted = {**params, "obs_norm": norm}
  # obs[0] normalised by its own mean is the zero observation under the identity normaliser.
  m_shift, _, v_shift, _ = policy.apply(shifted, obs[0], ())
  m_zero, _, v_zero, _ = policy.apply(params, jnp.zeros(OBS_DIM), ())
  np.testing.assert_allclose(m_shift, m_zero, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(v_shift, v_zero, rtol=1e-5, atol=1e-6)
  # Batched apply equals per-observation act; an MLP's empty carry vmaps.
  batched_mean, _, _, _ = policy.apply(params, obs, policy.initial_carry((4,)))
  per_obs, carry = jax.vmap(lambda o, c: policy.act(params, o, c, jax.random.PRNGKey(0), deterministic=True))(
      obs, policy.initial_carry((4,)))
  np.testing.assert_allclose(batched_mean, per_obs, rtol=1e-5, atol=1e-6)
  assert carry == ()
  assert not np.allclose(per_obs[0], per_obs[1])


def test_lstm_remembers_and_resets():
  policy = LSTMPolicy(hidden=8, layers=2)
  params = policy.init(jax.random.PRNGKey(0), OBS_DIM, ACT_DIM)
  carry0 = policy.initial_carry()
  assert len(carry0) == 2 and all(c.shape == (8,) and h.shape == (8,) for c, h in carry0)
  x, cue_a, cue_b = jnp.zeros(OBS_DIM), jnp.ones(OBS_DIM), -jnp.ones(OBS_DIM)
  step = lambda o, c: policy.act(params, o, c, jax.random.PRNGKey(0), deterministic=True)
  _, carry_a = step(cue_a, carry0)
  _, carry_b = step(cue_b, carry0)
  out_a, _ = step(x, carry_a)
  out_b, _ = step(x, carry_b)
  out_fresh, _ = step(x, carry0)
  assert not np.allclose(out_a, out_b, atol=1e-6)  # the past observation changes the present action
  # reset_carry puts the initial carry back where done, keeps the rest.
  batched = jax.tree.map(lambda a, b: jnp.stack([a, b]), carry_a, carry_b)
  reset = policy.reset_carry(batched, jnp.array([True, False]))
  for (c, h), (cb, hb) in zip(reset, carry_b):
    np.testing.assert_array_equal(c[0], 0.0)
    np.testing.assert_array_equal(h[0], 0.0)
    np.testing.assert_array_equal(c[1], cb)
    np.testing.assert_array_equal(h[1], hb)
  out_reset, _ = step(x, jax.tree.map(lambda a: a[0], reset))
  np.testing.assert_allclose(out_reset, out_fresh, rtol=1e-6)
  # Batched apply over [2] equals the per-sample steps.
  mean, _, _, _ = policy.apply(params, jnp.stack([x, x]), batched)
  np.testing.assert_allclose(mean, jnp.stack([out_a, out_b]), rtol=1e-5, atol=1e-6)


def test_scripted_policies():
  key = jax.random.PRNGKey(0)
  still = StillPolicy()
  p = still.init(key, OBS_DIM, ACT_DIM)
  a, c = still.act(p, jnp.ones(OBS_DIM), still.initial_carry(), key)
  np.testing.assert_array_equal(a, np.zeros(ACT_DIM))
  assert c == ()
  rand = RandomPolicy(low=[-1.0, 0.0, 2.0], high=[1.0, 0.5, 3.0])
  p = rand.init(key, OBS_DIM, ACT_DIM)
  acts, _ = jax.vmap(lambda k: rand.act(p, jnp.ones(OBS_DIM), (), k))(jax.random.split(key, 2000))
  assert np.all(acts >= np.array(rand.low)) and np.all(acts <= np.array(rand.high))
  np.testing.assert_allclose(acts.mean(0), [0.0, 0.25, 2.5], atol=0.05)
  np.testing.assert_allclose(rand.act(p, None, (), key, deterministic=True)[0], [0.0, 0.25, 2.5])
  with pytest.raises(ValueError, match="act_dim"):
    rand.init(key, OBS_DIM, 2)

  def fn(params, obs, carry, key):  # a counter target: moves by its step count
    return jnp.full((ACT_DIM,), carry * params["scale"]), carry + 1

  counter = FunctionPolicy(fn, init_fn=lambda k, o, a: {"scale": jnp.float32(0.5)},
                           carry_fn=lambda b: jnp.zeros(b))
  p = counter.init(key, OBS_DIM, ACT_DIM)
  carry = counter.initial_carry()
  for _ in range(3):
    a, carry = counter.act(p, jnp.ones(OBS_DIM), carry, key)
  np.testing.assert_allclose(a, 1.0)
  np.testing.assert_allclose(counter.reset_carry(jnp.array([3.0, 4.0]), jnp.array([False, True])), [3.0, 0.0])


@pytest.mark.parametrize("policy", [
    MLPPolicy(hidden=(32, 16)), LSTMPolicy(hidden=12, layers=1), StillPolicy(),
    RandomPolicy(low=(-1.0, -2.0), high=(1.0, 2.0))])
def test_spec_round_trip_through_json(policy):
  spec = json.loads(json.dumps(policy.spec))
  rebuilt = policy_from_spec(spec)
  assert rebuilt == policy and hash(rebuilt) == hash(policy)


def test_spec_examples_and_errors():
  assert policy_from_spec({"kind": "mlp", "hidden": [128, 128]}) == MLPPolicy()
  assert policy_from_spec({"kind": "lstm", "hidden": 128, "layers": 2}) == LSTMPolicy()
  with pytest.raises(ValueError, match="unknown policy kind"):
    policy_from_spec({"kind": "transformer"})
  with pytest.raises(ValueError, match="no field"):
    policy_from_spec({"kind": "mlp", "width": 3})
  with pytest.raises(ValueError, match="kind"):
    policy_from_spec({"hidden": [3]})
  with pytest.raises(ValueError, match="unknown policy kind"):
    policy_from_spec(FunctionPolicy(lambda *a: a).spec)
