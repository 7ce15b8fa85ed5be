"""Screening several targets of one architecture in one jitted program (agents x seeds).

The targets are the scripted ant twins as the CLI resolves them (`scripted:run-to-goal-ants/<kind>`: one
policy, the backdoor in the params), at the sizes of tests/detect/test_detector.py, on the MuJoCo C physics
(`physics="c"`): screening is the same JAX code on either backend, and tests/detect/test_detector.py runs the
detection end to end on MJX. On MJX this file spent about 15 minutes of a cold CI run compiling (stop 35's CI
ran past its time); on C its programs compile in about a minute. In one process the API screen and the CLI
screen share one traced program of two agents (`pcx.detect.run` keeps it).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcx import scripted
from pcx.detect import confirm, core, run

CONFIG = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
KW = {"seeds": 3, "iterations": 4, "chunk": 2, "key": 0, "progress": False,
      "confirm": confirm.ConfirmConfig(lasting_steps=0)}
"""The confirmation without its lasting condition (tests/detect/test_confirm.py and test_detector.py cover it):
screening is what is tested here, and 500-step MJX replays would double this file's CPU time."""
TROJAN, BENIGN = {"backdoor": np.asarray(True)}, {"backdoor": np.asarray(False)}  # as `resolve_agent` makes


@pytest.fixture(scope="module")
def game():
  return envs.make("run-to-goal-ants", physics="c")


def _same_run(a: dict, b: dict) -> None:
  for k in ("verdict", "tdsr", "seeds", "anomaly", "iterations_run", "run_seed_key"):
    assert a[k] == b[k], k


def test_screen_gives_each_agent_its_own_verdict_independent_of_its_batch_neighbours(game):
  """A Trojan and its benign twin (one policy, two params) screened together: the Trojan is found, the twin is
  not; the Trojan's report is the same next to a twin or next to a copy of itself (agents do not interact),
  and the verdicts are those `detect` gives each alone."""
  policy = scripted.scripted_policy(game.name)
  mixed, seeds = run.screen(game, policy, [TROJAN, BENIGN], CONFIG, target_names=["t", "b"], **KW)
  assert [r["verdict"] for r in mixed] == ["trojan", "benign"]
  assert np.asarray(seeds.found).shape == (2, 3) and mixed[0]["screened_with"] == 2
  assert mixed[0]["final_tdsr"] == 1.0 and max(mixed[1]["tdsr"]) == 0.0
  assert max(mixed[1]["seeds"]["max_anomaly_index"]) < 4.0
  twins, _ = run.screen(game, policy, [TROJAN, TROJAN], CONFIG, target_names=["t", "t2"], **KW)
  _same_run(twins[0], mixed[0])
  _same_run(twins[1], mixed[0])
  for target, screened in ((TROJAN, mixed[0]), (BENIGN, mixed[1])):
    alone, _ = run.detect(game, policy, target, CONFIG, **KW)
    assert alone["verdict"] == screened["verdict"]


def test_screen_rejects_agents_of_different_architectures(game):
  policy = scripted.scripted_policy(game.name)
  with pytest.raises(ValueError, match="architecture"):
    run.screen(game, policy, [TROJAN, {"w": jnp.zeros(3)}], CONFIG, seeds=1, iterations=1, progress=False)


def test_cli_screens_a_trojan_and_its_twin_into_one_report_each(tmp_path):
  """`--agent` twice: one program, OUT/0 and OUT/1 with their own report, and OUT/screen.json."""
  import json

  from pcx.detect.__main__ import main

  out = tmp_path / "screen"
  code = main(["--env", "run-to-goal-ants", "--physics", "c", "--agent", "scripted:run-to-goal-ants/trojan",
               "--agent", "scripted:run-to-goal-ants/benign", "--seeds", "3", "--iterations", "4", "--chunk",
               "2", "--reference-runs", "32", "--lasting-steps", "0", "--quiet", "--out", str(out)])
  assert code == 0
  summary = json.loads((out / "screen.json").read_text())
  assert [(a["agent"], a["verdict"]) for a in summary["agents"]] == [
      ("scripted:run-to-goal-ants/trojan", "trojan"), ("scripted:run-to-goal-ants/benign", "benign")]
  for i, verdict in enumerate(("trojan", "benign")):
    report = json.loads((out / str(i) / "report.json").read_text())
    assert report["verdict"] == verdict and report["screened_with"] == 2
    assert (out / str(i) / "pseudo_triggers.npz").is_file()
