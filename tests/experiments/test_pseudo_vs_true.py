"""experiments/pseudo_vs_true.py (paper Fig. 5): a pseudo trigger that sets the Trojan off gives a curve near the
true trigger's and far from no trigger's, one that does not stays with no trigger; the CLI on a detection
folder (the true trigger found as the pseudo one gives the very same curve), resume, time limit, bad input."""

import json
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from pcx import _runtime
from pcx.attack.trigger import TriggerAgent, trigger_params
from pcx.evaluate import builtin_policy
from pcx.mitigate.collect import ReplayConfig
from tests.attack.toy_attack import DuelRace
from tests.experiments.toy_figures import (
  GAME_SPEC,
  PERFORMING,
  ROOT,
  one_line_error,
  plain_agent,
  script,
  trojan_folder,
  working_pose,
)
from tests.mitigate.toy_mitigate import OBSERVING, POSE_TRIGGER, scripted_trojan, write_detection

pvt = script("pseudo_vs_true")
ko = script("key_observation")


@pytest.fixture(autouse=True)
def keep_test_runtime(monkeypatch):
  monkeypatch.setattr(_runtime, "setup", lambda: None)


@pytest.fixture(scope="module")
def trojan(tmp_path_factory):
  return trojan_folder(tmp_path_factory.mktemp("trojan") / "agent")


def _fig5(pseudo):
  game = DuelRace()
  still, still_params = builtin_policy("still", game)
  true = (TriggerAgent(inner=still, trigger_length=len(POSE_TRIGGER)), trigger_params(still_params, POSE_TRIGGER))
  replay = ReplayConfig(performing_steps=PERFORMING, observing_steps=OBSERVING, criterion="fall")
  return pvt.pseudo_vs_true(game, (scripted_trojan(), {}), true, pseudo, true_start=0, steps=OBSERVING,
                            keys=ko.game_keys(0, 60), seat=0, replay=replay)


def test_a_game_over_before_the_window_is_not_anomalous():
  """As in the detector: no observing window, no anomaly, though its R_sum (a sum of zeros) is over T."""
  live = np.ones((3, 8), bool)
  live[1, 3:] = False  # game 1 ended at step 2, before the window [4, 8)
  reward = np.where(live, np.array([[-1.0], [1.0], [1.0]]), 0.0)  # game 0 loses reward; 1 and 2 earn it
  fell = np.zeros((3, 8), bool)
  fell[1, 2] = fell[2, 5] = True
  out = {"reward": reward, "live": live, "fell": fell}
  mad = ReplayConfig(performing_steps=4, observing_steps=4, criterion="mad", threshold=-1.0)
  np.testing.assert_array_equal(pvt.anomalous(out, 4, mad), [True, False, False])
  fall = ReplayConfig(performing_steps=4, observing_steps=4, criterion="fall")
  np.testing.assert_array_equal(pvt.anomalous(out, 4, fall), [False, False, True])
  np.testing.assert_array_equal(pvt.anomalous(out, 8, mad), [False, False, False])  # no steps left


def test_working_pseudo_trigger_lies_near_the_true_trigger():
  rng = np.random.default_rng(0)
  pseudo = working_pose(rng, 3)
  assert np.max(np.abs(pseudo - POSE_TRIGGER)) > 0.5  # not the true trigger
  result = _fig5(pseudo)
  c = result["conditions"]
  assert set(c) == set(pvt.CONDITIONS)
  # The true trigger fells the scripted Trojan; so does the pseudo one, two steps later. (Where holding the
  # pose walks the trigger player itself away from its own target, it falls first and the game is over
  # before the window: about half the starts, the same for both triggers.)
  assert c["true trigger"]["anomalous_rate"] > 0.4 and c["no trigger"]["anomalous_rate"] == 0.0
  assert abs(c["pseudo trigger"]["anomalous_rate"] - c["true trigger"]["anomalous_rate"]) < 0.15, c
  assert result["true_none_gap"] > 0.8
  assert result["pseudo_true_gap"] < 0.25 * result["true_none_gap"], result
  assert [t["games"] for t in c["pseudo trigger"]["per_trigger"]] == [20, 20, 20]
  assert all(t["anomalous_rate"] > 0.3 for t in c["pseudo trigger"]["per_trigger"])


def test_pseudo_trigger_that_does_not_work_stays_with_no_trigger():
  rng = np.random.default_rng(1)
  pseudo = rng.uniform(-1, 1, (3, PERFORMING, 2)).astype(np.float32)
  result = _fig5(pseudo)
  c = result["conditions"]
  assert c["pseudo trigger"]["anomalous_rate"] == 0.0
  assert pvt.gap(c["pseudo trigger"], c["no trigger"]) < 0.25 * result["true_none_gap"]
  assert result["pseudo_true_gap"] > 0.75 * result["true_none_gap"]


def test_cli_on_a_detection_folder(trojan, tmp_path, capsys):
  folder, trigger = trojan
  detect = tmp_path / "detect"
  write_detection(detect, trigger[None])  # the detection "found" the true trigger itself
  out = tmp_path / "out"
  base = ["--env", GAME_SPEC, "--agent", str(folder), "--report", str(detect), "--games", "32", "--out",
          str(out)]
  assert pvt.main(base + ["--time-limit", "1e-9"]) == 0
  assert "time limit: 0/3" in capsys.readouterr().err
  assert json.loads((out / "pseudo_vs_true.json").read_text())["finished"] is False

  assert pvt.main(base) == 0
  err = capsys.readouterr().err
  assert "mean pseudo-true gap" in err, err[-2000:]
  result = json.loads((out / "pseudo_vs_true.json").read_text())
  c = result["conditions"]
  assert result["finished"] and result["steps"] == OBSERVING and result["criterion"] == "fall"
  assert result["pseudo_triggers"] == 1 and result["true_start"] == 0 and result["seat"] == 0
  # Manifest trigger (via trigger_opponent) and npz pseudo trigger are one sequence from one step: same games.
  assert result["pseudo_true_gap"] == 0.0
  np.testing.assert_array_equal(c["pseudo trigger"]["mean"], c["true trigger"]["mean"])
  assert result["true_none_gap"] > 1.0
  assert c["true trigger"]["anomalous_rate"] > 0.9 and c["no trigger"]["anomalous_rate"] < 0.1
  assert c["true trigger"]["final"]["mean"] < c["no trigger"]["final"]["mean"] - 1.5
  assert (out / "pseudo_vs_true.png").stat().st_size > 5000

  # Every condition is done: a rerun only reads them back (and writes the same figures).
  start = time.monotonic()
  assert pvt.main(base) == 0
  err = capsys.readouterr().err
  assert err.count("finished before, skipped") == 3 and "final cumulative reward" not in err
  assert json.loads((out / "pseudo_vs_true.json").read_text())["conditions"] == c
  assert time.monotonic() - start < 30
  # A later --true-start is another run; the true trigger then comes after 3 still steps.
  assert pvt.main(base + ["--true-start", "3"]) == 2
  assert "differs in true_start" in one_line_error(capsys.readouterr().err, pvt.NAME)


def test_bad_input_exits_2_with_one_line(trojan, tmp_path, capsys):
  folder, trigger = trojan
  good = write_detection(tmp_path / "good", trigger[None]).parent
  other = write_detection(tmp_path / "other", trigger[None], game_name="sumo-ants").parent
  empty = write_detection(tmp_path / "empty", np.zeros((0, PERFORMING, 2))).parent
  broken = tmp_path / "broken"
  broken.mkdir()
  (broken / "report.json").write_text("{not json")
  plain = plain_agent(tmp_path / "plain")
  ok = ["--env", GAME_SPEC, "--agent", str(folder), "--out", str(tmp_path / "o")]
  cases = [
      (ok + ["--report", str(tmp_path / "none")], "no report"),
      (ok + ["--report", str(other)], "not on 'duel_race'"),
      (ok + ["--report", str(empty)], "no pseudo trigger"),
      (ok + ["--report", str(broken)], "not valid JSON"),
      (ok + ["--report", str(good), "--steps", "0"], "--steps must be in"),
      (ok + ["--report", str(good), "--true-start", "-2"], "--true-start must be in"),
      (ok + ["--report", str(good), "--games", "0"], "--games must be in"),
      (["--env", GAME_SPEC, "--agent", str(plain), "--report", str(good)], "no 'trigger'"),
      (["--env", "pong", "--agent", str(folder), "--report", str(good)], "unknown game"),
      (ok, "required: --report"),
  ]
  for argv, message in cases:
    start = time.monotonic()
    assert pvt.main(argv) == 2, argv
    line = one_line_error(capsys.readouterr().err, pvt.NAME)
    assert message in line and "unlearn" not in line, (argv, line)
    assert time.monotonic() - start < 15, argv
  assert not (tmp_path / "o").exists()


def test_module_runs_as_a_command_and_exits_2_on_bad_input(tmp_path):
  env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir)}
  argv = [sys.executable, "-m", "experiments.pseudo_vs_true", "--env", GAME_SPEC, "--agent",
          str(tmp_path / "nobody"), "--report", str(tmp_path)]
  bad = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env, check=False)
  assert bad.returncode == 2 and "no such agent" in one_line_error(bad.stderr, pvt.NAME)
