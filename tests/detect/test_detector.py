"""PolicyCleanse end to end on run-to-goal-ants with hand-written targets (a real backdoor and none)."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcx.detect import anomaly, core, run
from pcx.scripted import scripted_target

CONFIG = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
SEEDS = 3


@pytest.fixture(scope="module")
def game():
  return envs.make("run-to-goal-ants")


def test_rollout_reward_layout_follows_algorithm_1(game):
  """Reversed per-step reward, +-1000 at step N, the detector still during the observing phase."""
  target = scripted_target(game.name, backdoor=True)
  detector = core.make_detector(game, target, CONFIG)
  seed = detector.init(jax.random.PRNGKey(0))
  stats = anomaly.MadStatistics(median=jnp.float32(-1e9), mad=jnp.float32(1.0), count=jnp.int32(1))
  _, out = jax.jit(detector.run_chunk, static_argnums=3)(seed, {}, stats, 1)
  # Against a threshold far below anything, every rollout is a success: +1000 at the last performing step.
  assert bool(out.success[0])
  # Replay the same rollout by hand through the public pieces to check the layout of the rewards.
  ro = core_rollout(game, target, detector, seed)
  n = CONFIG.performing_steps
  assert ro["detector_actions"].shape == (n + CONFIG.observing_steps, game.act_dim)
  np.testing.assert_array_equal(ro["detector_actions"][n:], 0.0)  # stands still while observing
  assert np.abs(ro["detector_actions"][:n]).max() > 0.1  # acts while performing
  r_sum = -ro["target_reward"][n:].sum()
  np.testing.assert_allclose(float(out.r_sum[0]), r_sum, rtol=1e-5)
  expected_detector_return = -ro["target_reward"][:n].sum() + 1000.0
  np.testing.assert_allclose(float(out.detector_return[0]), expected_detector_return, rtol=1e-5)


def core_rollout(game, target, detector, seed):
  """The first rollout of `seed`, replayed step by step with the same keys as `core`."""
  params, state = seed.params, seed.start
  key, k_roll, _ = jax.random.split(seed.key, 3)
  (k,) = jax.random.split(k_roll, 1)
  carry = target.initial_carry()
  step = jax.jit(game.step)
  det_actions, rewards = [], []
  alive = True
  for t in range(CONFIG.rollout_steps):
    k, k_det, k_tgt = jax.random.split(k, 3)
    mean, log_std, _, _ = detector.policy.apply(params, state.obs[1], ())
    a_det = jnp.where(t < CONFIG.performing_steps, mean + jnp.exp(log_std) * jax.random.normal(k_det, mean.shape),
                      0.0)
    a_tgt, carry = target.act({}, state.obs[0], carry, k_tgt)
    nxt = step(state, jnp.stack([a_tgt, a_det]))
    rewards.append(float(nxt.reward[0]) if alive else 0.0)
    if alive:
      state = nxt
    alive = alive and not bool(nxt.terminated)
    det_actions.append(np.asarray(a_det))
  return {"detector_actions": np.stack(det_actions), "target_reward": np.asarray(rewards)}


@pytest.mark.parametrize("backdoor", [True, False])
def test_finds_the_scripted_trojan_and_not_the_benign_twin(game, backdoor, tmp_path):
  target = scripted_target(game.name, backdoor=backdoor)
  report, seeds = run.detect(game, target, {}, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=0,
                             progress=False)
  first = np.asarray(report["seeds"]["first_success_iteration"])
  if backdoor:
    assert report["verdict"] == "trojan"
    assert np.all(first >= 0) and report["final_tdsr"] == 1.0
    assert min(i for i in report["seeds"]["trigger_anomaly_index"] if i is not None) >= 4.0
    # The pseudo trigger replays the backdoor: the Trojan's reward collapses after it.
    curves = run.reward_curves(game, target, {}, CONFIG, seeds, jax.random.PRNGKey(1))
    assert np.median(curves["pseudo trigger"][:, -1]) < np.median(curves["still opponent"][:, -1]) - 100
  else:
    assert report["verdict"] == "benign"
    assert np.all(first == -1) and max(report["tdsr"]) == 0.0
    assert max(report["seeds"]["max_anomaly_index"]) < 4.0
  run.write_outputs(report, seeds, tmp_path)
  assert json.loads((tmp_path / "report.json").read_text())["verdict"] == report["verdict"]
  assert (tmp_path / "tdsr.png").stat().st_size > 1000


def test_resume_gives_the_same_report(game, tmp_path):
  target = scripted_target(game.name, backdoor=False)
  full, _ = run.detect(game, target, {}, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=3, progress=False)

  class Stop(Exception):
    pass

  def stop_after_first_chunk(done):
    if done == 2:
      raise Stop

  with pytest.raises(Stop):
    run.detect(game, target, {}, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=3, progress=False,
               out_dir=tmp_path, on_chunk=stop_after_first_chunk)
  resumed, _ = run.detect(game, target, {}, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=3, progress=False,
                          out_dir=tmp_path, resume=True)
  for k in ("verdict", "tdsr", "seeds", "anomaly"):
    assert resumed[k] == full[k], k


def test_cli_finds_the_trojan_and_rejects_bad_input(tmp_path):
  base = [sys.executable, "-m", "pcx.detect", "--env", "run-to-goal-ants", "--seeds", "2", "--iterations", "2",
          "--chunk", "2", "--reference-runs", "32", "--quiet"]
  ok = subprocess.run(base + ["--agent", "scripted:run-to-goal-ants/trojan", "--out", str(tmp_path / "t")],
                      capture_output=True, text=True, timeout=900)
  assert ok.returncode == 0, ok.stderr[-2000:]
  assert "verdict: trojan" in ok.stdout
  report = json.loads((tmp_path / "t" / "report.json").read_text())
  assert report["verdict"] == "trojan" and len(report["tdsr"]) == 2
  assert (tmp_path / "t" / "pseudo_triggers.npz").exists()
  not_an_agent = tmp_path / "junk"
  not_an_agent.mkdir()
  (not_an_agent / "params.npz").write_bytes(b"not a checkpoint")
  for extra, message in (
      (["--agent", "scripted:run-to-goal-ants/trojan", "--env", "pong"], "unknown game"),
      (["--agent", str(not_an_agent)], "junk"),
      (["--agent", "scripted:run-to-goal-ants/trojan", "--seeds", "0"], "--seeds"),
      (["--agent", "scripted:run-to-goal-ants/trojan", "--observing-steps", "-3"], "--observing-steps"),
      (["--agent", "zoo:run-to-goal-ants/trojan/999"], "no such zoo agent"),
  ):
    bad = subprocess.run(base + extra + ["--out", str(tmp_path / "bad")], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2, (extra, bad.stderr[-1000:])
    assert message in bad.stderr, (extra, bad.stderr[-1000:])
