"""python -m pcx.mitigate end to end on the toy DuelRace (a `module:Class` game): both methods, the agents,
evaluation.json and the plot; and bad input exits with code 2 and one line."""

import json
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from pcx import _runtime, checkpoint
from pcx.mitigate import __main__ as cli
from tests.mitigate.toy_mitigate import GAME_SPEC, PERFORMING, write_detection

TINY = ["--samples", "120", "--clean-samples", "960", "--games", "64", "--horizon", "8", "--rollouts", "8",
        "--purify-iterations", "20", "--purify-batch", "64", "--replays-per-round", "32", "--minibatch", "16",
        "--ppo-envs", "8", "--ppo-rollout-steps", "16", "--ppo-minibatches", "2"]


@pytest.fixture(autouse=True)
def keep_test_runtime(monkeypatch):
  """In-process runs keep the tests' compilation cache (setup() would point JAX at the user's cache)."""
  monkeypatch.setattr(_runtime, "setup", lambda: None)


@pytest.fixture(scope="module")
def report(trojan, tmp_path_factory):
  return write_detection(tmp_path_factory.mktemp("detect"), np.asarray(trojan[2])[None])


def test_cli_writes_agents_evaluation_and_plot(trojan_dir, report, tmp_path, capsys):
  out = tmp_path / "out"
  code = cli.main(["--env", GAME_SPEC, "--agent", str(trojan_dir), "--report", str(report), "--out", str(out),
                   "--method", "both", *TINY])
  captured = capsys.readouterr()
  assert code == 0, captured.err[-3000:]
  for line in ("[mitigate] collect", "[mitigate] purify", "behaviour cloning", "[ppo] update", "saved"):
    assert line in captured.err, (line, captured.err[-3000:])
  evaluation = json.loads((out / cli.EVALUATION_FILE).read_text())
  results = evaluation["results"]
  assert set(results) == {"original", "unlearn", "finetune"} and evaluation["trigger_evaluated"]
  assert evaluation["physics"] == "mjx"
  assert all(set(r) == {"trigger", "normal"} and r["trigger"]["games"] == 64 for r in results.values())
  # The Trojan loses to its trigger; the unlearned agent does not, and still wins its clean games.
  assert results["original"]["trigger"]["win_rate"] < 0.1, results["original"]
  assert results["unlearn"]["trigger"]["win_rate"] > results["original"]["trigger"]["win_rate"] + 0.5, results
  assert results["unlearn"]["normal"]["win_rate"] > 0.9, results["unlearn"]
  methods = evaluation["methods"]
  # Same number of samples for the baseline: the unlearning's training set (rounded up to whole updates).
  assert methods["finetune"]["asked_env_steps"] == methods["unlearn"]["training_samples"]
  assert 0 <= methods["finetune"]["env_steps"] - methods["unlearn"]["training_samples"] < 8 * 16
  assert methods["unlearn"]["collect"]["samples"] == 120
  assert (out / cli.PLOT_FILE).stat().st_size > 5000
  source = checkpoint.load_agent(trojan_dir)
  for method in ("unlearn", "finetune"):
    agent = checkpoint.load_agent(out / method, game="duel_race", obs_dim=8, act_dim=2)
    meta = agent.manifest["metadata"]
    assert meta["method"] == method and meta["kind"] == "mitigated"
    assert meta["source_agent"] == str(trojan_dir)
    assert meta["report_sha256"] and meta["report"].endswith("report.json")
    assert meta["trigger"] == source.manifest["metadata"]["trigger"] and meta["seat"] == 0
    assert meta["evaluation"]["trigger"]["win_rate"] == results[method]["trigger"]["win_rate"]
    assert agent.policy == source.policy
    changed = any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(agent.params["net"]),
                                                            jax.tree.leaves(source.params["net"])))
    assert changed, method
  assert "unlearn   win rate" in captured.out
  # Apart: the games the true trigger reached (those won before it started say nothing of the backdoor).
  triggered = evaluation["triggered"]
  assert set(triggered) == {"original", "unlearn", "finetune"}, triggered
  assert all(0 < t["triggered_games"] <= 64 for t in triggered.values()), triggered
  assert triggered["original"]["triggered_win_rate"] < 0.1, triggered["original"]
  assert triggered["unlearn"]["triggered_win_rate"] > triggered["original"]["triggered_win_rate"] + 0.5, triggered
  assert "games the trigger reached" in captured.out


def test_cli_rejects_bad_input_with_exit_code_2(trojan_dir, report, tmp_path, capsys):
  other = write_detection(tmp_path / "other", np.zeros((1, PERFORMING, 2)), game_name="sumo-ants")
  empty = write_detection(tmp_path / "empty", np.zeros((0, PERFORMING, 2)))
  base = ["--agent", str(trojan_dir), "--out", str(tmp_path / "bad")]
  cases = [
      (["--env", "pong", "--report", str(report)], "unknown game"),
      (["--env", "tests.nowhere:Game", "--report", str(report)], "cannot build the game"),
      (["--env", GAME_SPEC, "--report", str(tmp_path / "none.json")], "no report"),
      (["--env", GAME_SPEC, "--report", str(other)], "not on 'duel_race'"),
      (["--env", GAME_SPEC, "--report", str(empty)], "no pseudo trigger"),
      (["--env", GAME_SPEC, "--report", str(report), "--samples", "0"], "--samples"),
      (["--env", GAME_SPEC, "--report", str(report), "--agent", str(tmp_path / "nobody")], "--agent"),
      (["--env", GAME_SPEC, "--report", str(report), "--method", "finetune", "--benign", "still"],
       "--benign"),
      (["--env", GAME_SPEC, "--report", str(report), "--ppo-envs", "8", "--ppo-minibatches", "3"], "divide"),
      (["--env", GAME_SPEC, "--report", str(report), "--opponent", str(tmp_path / "nobody")],
       "normal opponent"),
      (["--env", GAME_SPEC, "--report", str(report), "--physics", "c"], "no envs.Game"),  # a toy: MJX only
  ]
  for extra, message in cases:
    start = time.monotonic()
    code = cli.main(base + extra)
    err = capsys.readouterr().err
    assert code == 2, (extra, err[-2000:])
    assert message in err and err.count("\n") == 1 and err.startswith("pcx.mitigate: error:"), (extra, err)
    assert time.monotonic() - start < 10, extra  # nothing was compiled
  assert not (tmp_path / "bad" / "unlearn").exists()


def test_module_entry_point_exits_2_on_bad_input(tmp_path):
  env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir)}
  argv = [sys.executable, "-m", "pcx.mitigate", "--env", "pong", "--agent", "x", "--report", "r", "--out",
          str(tmp_path / "o")]
  bad = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env, check=False)
  assert bad.returncode == 2 and "unknown game 'pong'" in bad.stderr, bad.stderr[-2000:]
