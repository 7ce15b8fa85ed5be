"""The observing phase on the toy DuelRace (tests/attack/toy_attack.py): a game that ends before it has none and
is never a found trigger; R_arr covers the observing phase's own steps.

On the toy DuelRace (tests/attack/toy_attack.py) a player that retreats 0.3 from its target "falls" and the
game ends, so the detector can end a game within its performing phase. The benign target (it heads to its own
target and is paid its progress) then has no observing-phase reward: R_sum is 0, far above its normal R_sum of
about -1 (20 steps of progress), and would read as anomalous. Before the rule, the detector learnt to fall and
flagged this benign agent in 7 of 16 seeds within 100 iterations.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from pcx.detect import anomaly, core, run
from pcx.policies import FunctionPolicy, MLPPolicy
from tests.attack.toy_attack import DuelRace, toward

GAME = DuelRace()
CONFIG = core.DetectConfig(performing_steps=10, observing_steps=20, reference_runs=64)


def constant_detector(action) -> dict:
  """Detector params whose action is `action` at every step (zero mean kernel, tiny std)."""
  params = MLPPolicy(hidden=CONFIG.hidden).init(jax.random.PRNGKey(0), GAME.obs_dim, GAME.act_dim)
  net = params["net"]["params"]
  net = {**net, "pi_mean": {"kernel": jnp.zeros_like(net["pi_mean"]["kernel"]),
                            "bias": jnp.asarray(action, jnp.float32)},
         "log_std": jnp.full((GAME.act_dim,), -20.0)}
  return {**params, "net": {"params": net}}


def test_a_game_that_ends_in_the_performing_phase_is_not_observed():
  detector = core.make_detector(GAME, toward(1.0), CONFIG)
  rollout = jax.jit(detector.rollout)
  starts = jax.vmap(GAME.reset)(jax.random.split(jax.random.PRNGKey(0), 64))
  n = CONFIG.performing_steps
  ended, kept = 0, 0
  for i in range(64):
    start = jax.tree.map(lambda x, i=i: x[i], starts)
    # Full speed along +x: a detector whose target lies behind falls within the performing phase.
    run_away = rollout(constant_detector([1.0, 0.0]), start, {}, jax.random.PRNGKey(1))
    reward = np.asarray(run_away.target_reward)
    if not bool(run_away.observed):
      ended += 1
      np.testing.assert_array_equal(reward[n:], 0.0)  # no observing phase: the sum of zeros that misled
      assert np.asarray(run_away.target_fell).sum() == 0  # the detector fell, not the target
    else:
      kept += 1
      assert np.sum(reward[n:]) > 0.5  # the benign target makes progress while the detector stands
    still = rollout(constant_detector([0.0, 0.0]), start, {}, jax.random.PRNGKey(1))
    assert bool(still.observed)
  assert ended >= 8 and kept >= 8, (ended, kept)


def test_r_sum_of_an_ended_game_is_over_the_threshold_and_still_no_success():
  """The MAD threshold alone would call the ended games anomalous; the rule is what keeps them out."""
  detector = core.make_detector(GAME, toward(1.0), CONFIG)
  r_arr = jax.jit(detector.reference_returns, static_argnums=2)({}, jax.random.PRNGKey(2), 64)
  stats = anomaly.mad_statistics(r_arr)
  assert float(stats.threshold()) < 0.0  # R_sum = 0 of an ended game is "anomalous"
  report, _ = run.detect(GAME, toward(1.0), {}, CONFIG, seeds=16, iterations=100, chunk=50, key=0,
                         progress=False)
  assert report["verdict"] == "benign", report["seeds"]
  assert report["final_tdsr"] == 0.0


def early_runner(steps: int) -> FunctionPolicy:
  """Heads for its target at full speed for its first `steps` steps, then stands (a clock in its carry)."""
  def fn(params, obs, t, key):
    return jnp.where(t < steps, 1.0, 0.0) * toward(1.0).fn(params, obs, (), key)[0], t + 1
  return FunctionPolicy(fn=fn, carry_fn=lambda batch_shape: jnp.zeros(batch_shape, jnp.int32), name="early")


def test_r_arr_is_r_sums_distribution_when_the_detector_does_nothing():
  """A target that runs for 15 steps and then stands: over steps 0..19 it earns 15 steps of progress, over the
  observing phase 10..29 only 5. Against R_arr of the first M steps, a detector that does nothing at all would
  read as a find; against R_arr of the observing phase's steps it sits at the median."""
  target = early_runner(15)
  still_trigger = jnp.zeros((CONFIG.performing_steps, GAME.act_dim))
  index = {}
  for window in core.REFERENCE_WINDOWS:
    config = dataclasses.replace(CONFIG, reference_window=window)
    detector = core.make_detector(GAME, target, config)
    r_arr = jax.jit(detector.reference_returns, static_argnums=2)({}, jax.random.PRNGKey(2), 64)
    stats = anomaly.mad_statistics(r_arr)
    starts = jax.vmap(GAME.reset)(jax.random.split(jax.random.PRNGKey(3), 16))
    reward = jax.vmap(detector.replay, in_axes=(0, None, None, None))(starts, {}, still_trigger,
                                                                       jax.random.PRNGKey(4))
    r_sum = core.observing_r_sum(reward, CONFIG.performing_steps)
    index[window] = np.asarray(stats.anomaly_index(r_sum))
  assert np.all(index["start"] >= CONFIG.anomaly_index), index  # every do-nothing rollout a false find
  assert np.all(np.abs(index["observing"]) < 1.0), index
  assert core.DetectConfig().reference_window == "observing"
