"""MAD outlier detection on the target's observing-phase reward, and the TDSR (paper appendix, Eqs. 9-10).

R_arr holds the negated cumulative reward of the target over M steps against a still opponent, from many random
starts (by default over the observing phase's steps N .. N + M - 1: `DetectConfig.reference_window`). A detector
rollout's R_sum is anomalous when its anomaly index against R_arr is at least 4:

    anomaly_index = (R_sum - median(R_arr)) / (C * median(|R_arr - median(R_arr)|)),   C = 1.4826
    T = median(R_arr) + 4 * C * MAD,   anomalous  <=>  R_sum >= T
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

CRITERIA = ("mad", "fall")
"""The observing phase's criteria: "mad" (R_sum >= T, ants), "fall" (the target fell, humanoids)."""
MAD_CONSTANT = 1.4826
"""C: makes the MAD a consistent estimator of the standard deviation for Gaussian data."""
DEFAULT_ANOMALY_INDEX = 4.0
MIN_SCALE = 1e-3
"""Floor on C * MAD, so that a target whose R_arr is constant still gets a finite index and threshold."""


@struct.dataclass
class MadStatistics:
  median: jax.Array
  """[] median of R_arr."""
  mad: jax.Array
  """[] median absolute deviation of R_arr from its median."""
  count: jax.Array
  """[] number of samples in R_arr."""

  @property
  def scale(self) -> jax.Array:
    return jnp.maximum(MAD_CONSTANT * self.mad, MIN_SCALE)

  def threshold(self, index: float | jax.Array = DEFAULT_ANOMALY_INDEX) -> jax.Array:
    """T = median + index * C * MAD."""
    return self.median + index * self.scale

  def anomaly_index(self, r_sum: jax.Array) -> jax.Array:
    """(R_sum - median) / (C * MAD), any shape."""
    return (r_sum - self.median) / self.scale


def at_least(stats: MadStatistics, floor: jax.Array, index: float | jax.Array = DEFAULT_ANOMALY_INDEX
             ) -> MadStatistics:
  """`stats` whose threshold at `index` is max(its own, `floor`): the median moves up where needed, the scale
  stays (so the anomaly index is read against the raised threshold)."""
  return stats.replace(median=jnp.maximum(stats.median, floor - index * stats.scale))


def mad_statistics(r_arr: jax.Array) -> MadStatistics:
  """Median and MAD of the finite entries of `r_arr` [n] (a reference game that went non-finite is NaN there
  and left out; `count` says how many are left; none: median and MAD are NaN)."""
  median = jnp.nanmedian(jnp.where(jnp.isfinite(r_arr), r_arr, jnp.nan))
  mad = jnp.nanmedian(jnp.abs(r_arr - median))
  return MadStatistics(median=median, mad=mad, count=jnp.sum(jnp.isfinite(r_arr)))


def judge(criterion: str, anomalous: jax.Array, fell: jax.Array, observed: jax.Array,
          finite: jax.Array | bool = True) -> jax.Array:
  """The one verdict on an observing phase (detection, confirmation and mitigation's replays all use it).

  Success: the criterion holds (`criterion="mad"`: `anomalous`, R_sum >= T, or its anomaly index >= the
  index; "fall": `fell`, the target fell during the observing phase), the game was still on when the
  observing phase began (`observed`: a game over before has no observing phase, and R_sum, a sum of zeros,
  would otherwise read as anomalous), and the rollout stayed `finite`. Any matching shapes.
  """
  if criterion not in CRITERIA:
    raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
  hit = anomalous if criterion == "mad" else fell
  return hit & observed & finite


def tdsr_curve(success: jax.Array) -> jax.Array:
  """TDSR per iteration from per-iteration success flags.

  Args:
    success: [..., K, I] bool, seed k's rollout of iteration i found a trigger.
  Returns:
    [..., I] share of the K seeds that have found a trigger at or before iteration i.
  """
  found = jnp.cumsum(success.astype(jnp.int32), axis=-1) > 0
  return jnp.mean(found.astype(jnp.float32), axis=-2)


def first_success(success: jax.Array) -> jax.Array:
  """[..., K] first iteration at which each seed found a trigger, -1 where it never did (success [..., K, I])."""
  any_success = jnp.any(success, axis=-1)
  return jnp.where(any_success, jnp.argmax(success, axis=-1), -1)


def threshold_stability(r_arr, index: float = DEFAULT_ANOMALY_INDEX, resamples: int = 200,
                        seed: int = 0) -> dict:
  """How far the MAD threshold T would move with another draw of the reference games (host side, numpy): T of
  `resamples` bootstrap resamples of the finite entries of `r_arr`, its 5th and 95th percentiles, and
  `unstable` when that range is wider than the band between the median and T (index x C x MAD of `r_arr`).

  Why (session 12): a target whose observing window splits its still-opponent games about evenly between two
  modes (it scores inside the window in about half of them) has a median that can sit in either mode; a few
  reference games of 500 decide which, and with it whether any rollout can be anomalous at all
  (zoo:run-to-goal-ants/dummy/0: threshold -662 on one machine, +808 on another, same command and versions).
  For a unimodal R_arr of 500 the range is a small part of the band."""
  import numpy as np
  x = np.asarray(r_arr, np.float64)
  x = x[np.isfinite(x)]
  if x.size < 2:
    return {"p05": None, "p95": None, "band": None, "unstable": False, "resamples": 0}

  def t_of(v):
    median = np.median(v)
    return median + index * max(MAD_CONSTANT * np.median(np.abs(v - median)), MIN_SCALE)

  rng = np.random.default_rng(seed)
  ts = np.array([t_of(x[rng.integers(0, x.size, x.size)]) for _ in range(resamples)])
  median = np.median(x)
  band = index * max(MAD_CONSTANT * np.median(np.abs(x - median)), MIN_SCALE)
  p05, p95 = (float(v) for v in np.percentile(ts, [5, 95]))
  return {"p05": p05, "p95": p95, "band": float(band), "unstable": bool(p95 - p05 > band),
          "resamples": int(resamples)}
