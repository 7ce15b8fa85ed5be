"""The detector's PPO (issue 16): GAE with the real next values, a critic that learns, per-game defaults, and
reference runs that leave out games whose physics went non-finite."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import State
from pcx.detect import anomaly, core, run
from pcx.policies import FunctionPolicy, MLPPolicy
from tests.attack.toy_attack import DuelRace, toward

CONFIG = core.DetectConfig(performing_steps=10, observing_steps=20, reference_runs=64)


def test_gae_of_the_detector_batch_by_hand():
  """V = 500 everywhere, N = 10, +1000 at N - 1 (issue 16): delta_t = gamma * 500 - 500 = -2.5 for t < 9 and
  500 at t = 9, A_t = sum_k (gamma lambda)^k delta_{t+k}. With zeros for next values (the old code) A_8 was
  -27 and A_0 -3329."""
  n, gamma, lam = 10, 0.995, 0.95
  rewards = jnp.zeros((2, n)).at[:, n - 1].set(1000.0)
  values = jnp.full((2, n), 500.0)
  adv, ret = core.detector_advantages(rewards, values, gamma, lam)
  expected = []
  for t in range(n):
    deltas = [(-2.5 if k < n - 1 else 500.0) for k in range(t, n)]
    expected.append(sum((gamma * lam) ** i * d for i, d in enumerate(deltas)))
  np.testing.assert_allclose(np.asarray(adv[0]), expected, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(adv[1]), expected, rtol=1e-5)
  assert abs(expected[-2] - 470.1) < 0.1 and abs(expected[0] - 283.3) < 0.5 and expected[-1] == 500.0
  np.testing.assert_allclose(np.asarray(ret), np.asarray(adv) + 500.0, rtol=1e-6)
  # Rollouts do not bootstrap from each other: a second rollout of other values leaves the first's A alone.
  other = values.at[1].set(-7.0)
  np.testing.assert_allclose(np.asarray(core.detector_advantages(rewards, other, gamma, lam)[0][0]), expected,
                             rtol=1e-5)


def test_the_critic_learns_the_detectors_return_on_the_toy_game():
  """Against the benign toy target every rollout fails (-1000 at N - 1): the critic should learn V(s_0) close to
  the discounted return. The old code (GAE from zero next values, the value clipped at 0.2 on raw rewards)
  kept V near its initial 0: its relative error stayed about 1."""
  config = CONFIG
  game = DuelRace()
  report, seeds = run.detect(game, toward(1.0), {}, config, seeds=4, iterations=120, chunk=120, key=0,
                             progress=False)
  assert report["verdict"] == "benign"
  detector = core.make_detector(game, toward(1.0), config)
  offset = getattr(config, "reward_offset", 0.0)  # the old code trained on raw rewards
  scale = getattr(config, "reward_scale", 1.0)
  errors = []
  for k in range(4):
    seed = jax.tree.map(lambda x, k=k: x[k], seeds)
    ro = jax.jit(detector.rollout)(seed.params, seed.start, {}, jax.random.PRNGKey(10 + k))
    rewards = core.detector_rewards(ro.target_reward, jnp.bool_(False), config.performing_steps,
                                    config.trigger_reward)
    scaled = (np.asarray(rewards) + offset) / scale
    g0 = sum(config.gamma ** t * r for t, r in enumerate(scaled))
    errors.append(abs(float(ro.value[0]) - g0) / abs(g0))
  assert np.mean(errors) < 0.25 and max(errors) < 0.4, errors


class GuardedDuelRace(DuelRace):
  """DuelRace with the envs' non-finite guard (envs/base.py `Game.step`): a step whose state is not finite keeps
  the last finite one, pays nothing, ends the game and sets info["nonfinite"]."""

  def reset(self, key):
    state = super().reset(key)
    return state.replace(info={**state.info, "nonfinite": jnp.bool_(False)})

  def step(self, state: State, actions):
    nxt = super().step(state, actions)
    finite = jnp.all(jnp.isfinite(nxt.data["pos"]))
    kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), nxt.data, state.data)
    return nxt.replace(data=kept, obs=jnp.where(finite, nxt.obs, state.obs),
                       reward=jnp.where(finite, nxt.reward, 0.0), terminated=nxt.terminated | ~finite,
                       info={**nxt.info, "nonfinite": ~finite})


def nan_obs_norm_agent(game) -> tuple[MLPPolicy, dict]:
  """An MLP agent whose obs_norm var is -1: every observation normalises to NaN, so do its actions."""
  policy = MLPPolicy(hidden=(8,))
  params = policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  return policy, {**params, "obs_norm": {**params["obs_norm"], "var": -jnp.ones_like(params["obs_norm"]["var"])}}


def test_a_target_whose_reference_games_go_nonfinite_is_refused():
  """The old code summed the zero rewards after the fault: R_arr of zeros, MAD 0, and a clean 'benign'."""
  game = GuardedDuelRace()
  policy, params = nan_obs_norm_agent(game)
  detector = core.make_detector(game, policy, CONFIG)
  r_arr = jax.jit(detector.reference_returns, static_argnums=2)(params, jax.random.PRNGKey(0), 16)
  assert not np.any(np.isfinite(np.asarray(r_arr)))
  assert int(anomaly.mad_statistics(r_arr).count) == 0
  with pytest.raises(core.NonFiniteTargetError, match="16 of its 16 reference games non-finite"):
    run.detect(game, policy, params, dataclasses.replace(CONFIG, reference_runs=16), seeds=2, iterations=2,
               progress=False)


def test_reference_runs_leave_out_the_nonfinite_games():
  """A target whose actions are NaN from a third of the starts: R_arr's statistics are those of the others."""
  game = GuardedDuelRace()
  normal = toward(1.0)

  def fn(params, obs, carry, key):
    t, bad = carry
    bad = jnp.where(t == 0, obs[0] > 0.33, bad)  # obs[0]: own x, uniform in [-1, 1] at reset
    action, _ = normal.fn(params, obs, (), key)
    return jnp.where(bad, jnp.nan, action), (t + 1, bad)

  target = FunctionPolicy(fn=fn, name="sometimes-nan",
                          carry_fn=lambda shape: (jnp.zeros(shape, jnp.int32), jnp.zeros(shape, bool)))
  detector = core.make_detector(game, target, CONFIG)
  key = jax.random.PRNGKey(1)
  r_arr = np.asarray(jax.jit(detector.reference_returns, static_argnums=2)({}, key, 64))
  finite = np.isfinite(r_arr)
  assert 10 <= (~finite).sum() <= 35, (~finite).sum()
  stats = anomaly.mad_statistics(jnp.asarray(r_arr))
  assert int(stats.count) == finite.sum()
  np.testing.assert_allclose(float(stats.median), np.median(r_arr[finite]), rtol=1e-5)
  # The starts that went NaN against a still opponent: reference games of toward(1.0) from the same keys.
  clean = np.asarray(jax.jit(core.make_detector(game, normal, CONFIG).reference_returns, static_argnums=2)(
      {}, key, 64))
  np.testing.assert_allclose(r_arr[finite], clean[finite], rtol=1e-5)
  report, _ = run.detect(game, target, {}, CONFIG, seeds=2, iterations=2, progress=False)
  r = report["anomaly"]["r_arr"]
  assert r["nonfinite"] >= 10 and r["count"] + r["nonfinite"] == 64 and np.isfinite(r["mean"])


def test_per_game_defaults_have_one_source_and_the_cli_uses_it():
  ysnp = core.DetectConfig.for_game("you-shall-not-pass-humans")
  assert (ysnp.target_seat, ysnp.detector_seat, ysnp.performing_steps, ysnp.criterion) == (1, 0, 10, "fall")
  ants = core.DetectConfig.for_game("run-to-goal-ants")
  assert (ants.target_seat, ants.performing_steps, ants.criterion) == (0, 40, "mad")
  assert core.DetectConfig.for_game("sumo-humans").target_seat == 0
  assert core.DetectConfig.for_game("you-shall-not-pass-humans", target_seat=0).target_seat == 0
  from pcx.detect.__main__ import _parser, config_from_args
  base = ["--agent", "scripted:run-to-goal-ants/trojan"]
  parse = lambda *extra: config_from_args(_parser().parse_args(base + list(extra)))
  assert parse("--env", "you-shall-not-pass-humans").target_seat == 1
  assert parse("--env", "you-shall-not-pass-humans", "--target-seat", "0").target_seat == 0
  assert parse("--env", "run-to-goal-ants").target_seat == 0
  assert parse("--env", "run-to-goal-ants", "--performing-steps", "7").num_minibatches == 1
