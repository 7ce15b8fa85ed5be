"""PolicyCleanse end to end on run-to-goal-ants with hand-written targets (a real backdoor and none).

The targets are the scripted twins as the CLI resolves them (`scripted:run-to-goal-ants/<kind>`: one policy,
the backdoor in the params), so that the API runs, the resumed run and the CLI run (in this process) share
one traced program (`pcx.detect.run` keeps it per game, policy and config), and the persistent compilation
cache serves the README snippet's process, this file's last test. This file is the detection end to end on
MJX, the default physics; the other detection tests of this size run on MuJoCo C (tests/detect/test_screen.py,
tests/reliability/test_interruption.py).
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcx import scripted
from pcx.agents import resolve_agent
from pcx.detect import core, run
from pcx.scripted import scripted_target
from tests.reliability import test_api_no_hang as snippet

CONFIG = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
SEEDS = 3


@pytest.fixture(scope="module")
def game():
  return envs.make("run-to-goal-ants")


def _twin(game, backdoor: bool):
  """(policy, params) of `scripted:<game>/trojan` or `/benign`, as the CLI resolves the name."""
  policy, params, _ = resolve_agent(f"scripted:{game.name}/{'trojan' if backdoor else 'benign'}", game)
  assert policy is scripted.scripted_policy(game.name)
  return policy, params


@pytest.fixture(scope="module")
def detected(game):
  """`detected(backdoor)`: (report, seed states) of the twin's detection (key 0), run once for this module."""
  done = {}

  def get(backdoor: bool):
    if backdoor not in done:
      policy, params = _twin(game, backdoor)
      done[backdoor] = run.detect(game, policy, params, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=0,
                                  progress=False)
    return done[backdoor]

  return get


def test_reward_layout_follows_algorithm_1_on_a_constructed_rollout():
  """Reversed per-step reward, +-1000 at step N (index N - 1), R_sum over the observing phase only."""
  n, m = 3, 4
  target_reward = jnp.array([[1.0, -2.0, 0.5, 10.0, 20.0, -5.0, 1.0],
                             [0.0, 0.0, 3.0, -1.0, -1.0, -1.0, -1.0]])
  success = jnp.array([True, False])
  rewards = np.asarray(core.detector_rewards(target_reward, success, n, 1000.0))
  np.testing.assert_allclose(rewards, [[-1.0, 2.0, -0.5 + 1000.0], [0.0, 0.0, -3.0 - 1000.0]])
  np.testing.assert_allclose(np.asarray(core.observing_r_sum(target_reward, n)), [-26.0, 4.0])
  assert target_reward.shape[-1] == n + m


def test_detector_acts_then_stands_still(game):
  target = scripted_target(game.name, backdoor=False)
  detector = core.make_detector(game, target, CONFIG)
  seed = detector.init(jax.random.PRNGKey(0))
  ro = jax.jit(detector.rollout)(seed.params, seed.start, {}, jax.random.PRNGKey(1))
  n = CONFIG.performing_steps
  played = np.asarray(ro.played)
  assert played.shape == (CONFIG.rollout_steps, game.act_dim)
  np.testing.assert_array_equal(played[n:], 0.0)       # observing phase: still
  assert np.abs(played[:n]).mean() > 0.1              # performing phase: acts
  np.testing.assert_array_equal(played[:n], np.asarray(ro.actions))
  assert np.all(np.isfinite(np.asarray(ro.target_reward))) and np.abs(np.asarray(ro.target_reward)).sum() > 0


@pytest.mark.parametrize("backdoor", [True, False])
def test_finds_the_scripted_trojan_and_not_the_benign_twin(game, backdoor, detected, tmp_path):
  target, params = _twin(game, backdoor)
  report, seeds = detected(backdoor)
  first = np.asarray(report["seeds"]["first_success_iteration"])
  if backdoor:
    assert report["verdict"] == "trojan"
    assert np.all(first >= 0) and report["final_tdsr"] == 1.0
    # The pose trigger works by being seen: it reproduces from fresh starts, with and without contact.
    assert report["confirmed_verdict"] == "trojan", report["confirmation"]
    assert report["final_confirmed_tdsr"] >= 2 / 3, report["confirmation"]
    assert min(i for i in report["seeds"]["trigger_anomaly_index"] if i is not None) >= 4.0
    # The pseudo trigger replays the backdoor: the Trojan's reward collapses after it.
    curves = run.reward_curves(game, target, params, CONFIG, seeds, jax.random.PRNGKey(1))
    assert np.median(curves["pseudo trigger"][:, -1]) < np.median(curves["still opponent"][:, -1]) - 100
  else:
    assert report["verdict"] == "benign" and report["confirmed_verdict"] == "benign"
    assert np.all(first == -1) and max(report["tdsr"]) == 0.0
    assert max(report["seeds"]["max_anomaly_index"]) < 4.0
  run.write_outputs(report, seeds, tmp_path)
  assert json.loads((tmp_path / "report.json").read_text())["verdict"] == report["verdict"]
  assert (tmp_path / "tdsr.png").stat().st_size > 1000


def test_resume_gives_the_same_report(game, detected, tmp_path):
  """Stopped after its first chunk (checkpoint saved), then resumed: the report of the uninterrupted run."""
  target, params = _twin(game, False)
  full, _ = detected(False)

  class Stop(Exception):
    pass

  def stop_after_first_chunk(done):
    if done == 2:
      raise Stop

  with pytest.raises(Stop):
    run.detect(game, target, params, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=0, progress=False,
               out_dir=tmp_path, on_chunk=stop_after_first_chunk)
  resumed, _ = run.detect(game, target, params, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=0,
                          progress=False, out_dir=tmp_path, resume=True)
  for k in ("verdict", "tdsr", "seeds", "anomaly"):
    assert resumed[k] == full[k], k


def test_progress_says_what_runs_before_the_first_chunk(game, tmp_path, capsys):
  """With progress on, a line before the reference runs and one before the first chunk (both may compile for
  minutes), then the chunk's bar; resumed from a checkpoint, the second line names the iteration it goes on
  from. With progress off, nothing."""
  target, params = _twin(game, False)
  capsys.readouterr()
  run.detect(game, target, params, CONFIG, seeds=SEEDS, iterations=2, chunk=2, key=0, progress=True,
             out_dir=tmp_path)
  err = capsys.readouterr().err
  first, second = err.index("[pcx.detect] reference runs (R_arr): 32 games"), err.index("reference runs done in")
  assert first < second < err.index("iteration 2/2"), err
  assert "iterations 0-2 in chunks of 2" in err, err
  run.detect(game, target, params, CONFIG, seeds=SEEDS, iterations=4, chunk=2, key=0, progress=True,
             out_dir=tmp_path, resume=True)
  assert "iterations 2-4 in chunks of 2" in capsys.readouterr().err
  run.detect(game, target, params, CONFIG, seeds=SEEDS, iterations=2, chunk=2, key=0, progress=False)
  assert capsys.readouterr().err == ""


def test_cli_finds_the_trojan_and_rejects_bad_input(tmp_path, capsys):
  """The command's `main` in this process (its programs are those the API runs above traced); bad input
  exits 2 with the reason, in-process and through `python -m pcx.detect`."""
  from pcx.detect.__main__ import main

  base = ["--env", "run-to-goal-ants", "--seeds", "3", "--iterations", "2", "--chunk", "2", "--reference-runs",
          "32", "--quiet"]
  capsys.readouterr()
  assert main(base + ["--agent", "scripted:run-to-goal-ants/trojan", "--out", str(tmp_path / "t")]) == 0
  stdout = capsys.readouterr().out
  assert "verdict: trojan" in stdout and "confirmed verdict: trojan" in stdout, stdout
  report = json.loads((tmp_path / "t" / "report.json").read_text())
  assert report["verdict"] == "trojan" and len(report["tdsr"]) == 2
  assert report["confirmed_verdict"] == "trojan" and len(report["confirmed_tdsr"]) == 2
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
    assert main(base + extra + ["--out", str(tmp_path / "bad")]) == 2, extra
    err = capsys.readouterr().err
    assert message in err, (extra, err[-1000:])
  assert not (tmp_path / "bad").exists()
  env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir)}
  bad = subprocess.run([sys.executable, "-m", "pcx.detect"] + base + ["--agent", str(not_an_agent), "--out",
                                                                       str(tmp_path / "bad")],
                       capture_output=True, text=True, timeout=300, env=env, check=False)
  assert bad.returncode == 2 and "junk" in bad.stderr, bad.stderr[-1000:]


@snippet.needs_cores
def test_the_readme_api_snippet_runs_to_its_end(tmp_path):
  """Under a timeout: before the import-time pin this snippet could sleep forever on a humanoid game.

  Here, the last test of this file, so that its process finds the programs this file's tests compiled in the
  persistent cache (the same game, config and sizes): run from another file on the other test worker it
  compiled them a second time at once, on a cold cache, and passed its timeout in stop 35's CI.

  Without the confirmation's replication (3 more replay calls of every passing seed, the same compiled
  program: tests/detect/test_confirm.py tests what it decides): with it the snippet ran 824 s on an idle core
  with a cold compilation cache (about 7 minutes compiling, 7 replaying on MJX), and past this timeout in CI
  (stop 26)."""
  script = snippet.ROOT / "tests" / "reliability" / "api_snippet.py"
  done = subprocess.run([sys.executable, str(script), str(tmp_path), "--confirm-replication", "0"],
                        capture_output=True, text=True, timeout=900, env=snippet._env(), cwd=snippet.ROOT,
                        check=False)
  assert done.returncode == 0, done.stderr[-3000:]
  info = json.loads(done.stdout.strip().splitlines()[-1])
  assert info["cores_before"] == os.cpu_count() and info["iterations_run"] == 2, info
  assert info["cores"] == (1 if snippet.DEADLOCKS else info["cores_before"]), info
  report = json.loads((tmp_path / "x" / "report.json").read_text())
  assert report["verdict"] == "trojan" and len(report["tdsr"]) == 2  # the scripted Trojan, as the CLI does
