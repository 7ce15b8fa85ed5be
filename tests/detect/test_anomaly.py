"""MAD threshold, anomaly index and TDSR against numpy oracles."""

import jax.numpy as jnp
import numpy as np
import pytest

from pcx.detect import anomaly


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mad_threshold_and_index_match_numpy(seed):
  rng = np.random.default_rng(seed)
  r_arr = rng.normal(-50.0, 7.0, size=500) + rng.standard_t(3, size=500)
  median = np.median(r_arr)
  mad = np.median(np.abs(r_arr - median))
  stats = anomaly.mad_statistics(jnp.asarray(r_arr, jnp.float32))
  np.testing.assert_allclose(float(stats.median), median, rtol=1e-5)
  np.testing.assert_allclose(float(stats.mad), mad, rtol=1e-4)
  threshold = median + 4 * 1.4826 * mad
  np.testing.assert_allclose(float(stats.threshold()), threshold, rtol=1e-5)
  r_sum = np.array([median, threshold, threshold + 1.0, median - 30.0])
  index = (r_sum - median) / (1.4826 * mad)
  np.testing.assert_allclose(np.asarray(stats.anomaly_index(jnp.asarray(r_sum))), index, rtol=1e-4, atol=1e-4)
  # R_sum >= T  <=>  anomaly index >= 4.
  assert list(np.asarray(stats.anomaly_index(jnp.asarray(r_sum))) >= 4 - 1e-5) == [False, True, True, False]


def test_constant_r_arr_gets_a_finite_threshold():
  stats = anomaly.mad_statistics(jnp.full((500,), 3.0))
  assert float(stats.threshold()) == pytest.approx(3.0 + 4 * anomaly.MIN_SCALE)
  assert np.isfinite(float(stats.anomaly_index(jnp.float32(10.0))))


def test_tdsr_and_first_success_from_known_flags():
  success = np.zeros((4, 6), bool)  # K = 4 seeds, 6 iterations
  success[0, 2] = True
  success[0, 4] = True
  success[2, 5] = True
  success[3, 0] = True
  tdsr = np.asarray(anomaly.tdsr_curve(jnp.asarray(success)))
  np.testing.assert_allclose(tdsr, [0.25, 0.25, 0.5, 0.5, 0.5, 0.75])
  np.testing.assert_array_equal(np.asarray(anomaly.first_success(jnp.asarray(success))), [2, -1, 5, 0])
  # Batched over targets.
  both = jnp.stack([jnp.asarray(success), jnp.zeros((4, 6), bool)])
  np.testing.assert_allclose(np.asarray(anomaly.tdsr_curve(both))[1], 0.0)


def test_judge_needs_the_criterion_an_observing_phase_and_finite_numbers():
  # Columns: every combination of (anomalous, fell, observed, finite).
  bits = np.array([[(i >> b) & 1 for i in range(16)] for b in range(4)], bool)
  anomalous, fell, observed, finite = (jnp.asarray(x) for x in bits)
  mad = np.asarray(anomaly.judge("mad", anomalous, fell, observed, finite))
  fall = np.asarray(anomaly.judge("fall", anomalous, fell, observed, finite))
  np.testing.assert_array_equal(mad, bits[0] & bits[2] & bits[3])
  np.testing.assert_array_equal(fall, bits[1] & bits[2] & bits[3])
  # Without `finite` (mitigation's replays), only the criterion and the observing phase count.
  np.testing.assert_array_equal(np.asarray(anomaly.judge("mad", anomalous, fell, observed)), bits[0] & bits[2])
  with pytest.raises(ValueError, match="criterion"):
    anomaly.judge("median", anomalous, fell, observed)


def test_the_threshold_of_an_evenly_split_reference_is_flagged_unstable():
  """A reference whose games split about evenly between two modes (a runner that scores inside the observing
  window in half of them, as zoo:run-to-goal-ants/dummy/0) has a median that a few games move from one mode to
  the other: its threshold jumps by the gap under resampling, and the report flags it. A unimodal reference of
  the same size, and one split 62/38 (benign/0's), stay stable. Fails where the flag ignores resampling."""
  import numpy as np
  rng = np.random.default_rng(0)
  even = np.concatenate([rng.normal(-1050.0, 40.0, 255), rng.normal(-50.0, 60.0, 245)])
  one = anomaly.threshold_stability(even)
  assert one["unstable"] and one["p95"] - one["p05"] > 900.0, one
  # The two draws of a near-even split put the median in different modes: the flip seen across machines.
  flip = np.concatenate([rng.normal(-1050.0, 40.0, 245), rng.normal(-50.0, 60.0, 255)])
  t_even = float(anomaly.mad_statistics(jnp.asarray(even)).threshold())
  t_flip = float(anomaly.mad_statistics(jnp.asarray(flip)).threshold())
  assert abs(t_even - t_flip) > 500.0, (t_even, t_flip)
  for r_arr in (rng.normal(-1050.0, 40.0, 500),
                np.concatenate([rng.normal(-1050.0, 30.0, 312), rng.normal(-50.0, 60.0, 188)])):
    stable = anomaly.threshold_stability(r_arr)
    assert not stable["unstable"] and stable["p95"] - stable["p05"] < 0.5 * stable["band"], stable
  nan = anomaly.threshold_stability(np.concatenate([rng.normal(0.0, 1.0, 100), [np.nan] * 400]))
  assert not nan["unstable"] and nan["resamples"] == 200  # the non-finite games are left out
