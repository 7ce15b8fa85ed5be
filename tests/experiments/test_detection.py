"""experiments/detection.py: ROC / AUROC with ties, and a tiny zoo screened end to end (verdicts, resume, time
limit, bad input) on the toy game of tests/experiments/toy_detection.py."""

import itertools
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments import detection as det
from pcx import checkpoint
from pcx.detect import core
from tests.experiments import toy_detection as toy

TOY = ["--env", toy.GAME_SPEC, "--seeds", "8", "--iterations", "4", "--chunk", "2", "--performing-steps",
       str(toy.PERFORMING), "--observing-steps", str(toy.OBSERVING), "--reference-runs", "64", "--quiet"]
PROGRAM_1 = ["zoo:beacon/benign/0", "zoo:beacon/trojan/0"]  # mlp 4x4
PROGRAM_2 = ["zoo:beacon/trojan/1"]  # mlp 8x8


@pytest.fixture(scope="module", autouse=True)
def _tests_cache():
  """The script's `_runtime.setup()` keeps the tests' compilation cache."""
  with pytest.MonkeyPatch.context() as mp:
    mp.setenv("JAX_COMPILATION_CACHE_DIR", str(jax.config.jax_compilation_cache_dir))
    yield


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
  return toy.save_zoo(tmp_path_factory.mktemp("zoo"))


@pytest.fixture(scope="module")
def full_run(zoo, tmp_path_factory):
  """One uninterrupted run over the toy zoo: (its folder, detection.json)."""
  out = tmp_path_factory.mktemp("full")
  assert det.main(TOY + ["--zoo-root", str(zoo), "--out", str(out)]) == 0
  return out, json.loads((out / det.SUMMARY_FILE).read_text())


# ---- ROC / AUROC -------------------------------------------------------------------------------------------
def _mann_whitney(scores, labels):
  """P(Trojan score > benign score) + P(equal) / 2, over all pairs: the AUROC's definition."""
  pos = [s for s, y in zip(scores, labels) if y]
  neg = [s for s, y in zip(scores, labels) if not y]
  return sum((p > n) + 0.5 * (p == n) for p, n in itertools.product(pos, neg)) / (len(pos) * len(neg))


def test_auroc_of_a_hand_computed_example_with_ties():
  """Trojans 0.9, 0.8, 0.5; benign 0.8, 0.3, 0.3. Pairs won: 3 + (2 + one tie) + 2 = 7.5 of 9."""
  scores = [0.9, 0.8, 0.8, 0.5, 0.3, 0.3]
  labels = [True, True, False, True, False, False]
  fpr, tpr, thresholds = det.roc_curve(scores, labels)
  np.testing.assert_allclose(fpr, [0, 0, 1 / 3, 1 / 3, 1])
  np.testing.assert_allclose(tpr, [0, 1 / 3, 2 / 3, 1, 1])
  np.testing.assert_allclose(thresholds, [np.inf, 0.9, 0.8, 0.5, 0.3])
  assert det.auroc(scores, labels) == pytest.approx(7.5 / 9)
  # The tied pair (0.8, 0.8) is one threshold whatever the order: the benign agent first changes nothing.
  order = [0, 2, 1, 3, 5, 4]
  assert det.auroc([scores[i] for i in order], [labels[i] for i in order]) == pytest.approx(7.5 / 9)


def test_auroc_matches_the_pairwise_definition_on_many_ties():
  rng = np.random.default_rng(0)
  for _ in range(20):
    scores = rng.integers(0, 4, size=15).astype(float)
    labels = rng.random(15) < 0.5
    labels[:2] = [True, False]
    assert det.auroc(scores, labels) == pytest.approx(_mann_whitney(scores, labels))


def test_roc_of_a_perfect_and_a_useless_score():
  labels = [True, True, True, False, False]
  fpr, tpr, _ = det.roc_curve([5.0, 4.0, 3.0, 1.0, 0.0], labels)
  assert (0.0, 1.0) in set(zip(fpr.tolist(), tpr.tolist()))
  assert det.auroc([5.0, 4.0, 3.0, 1.0, 0.0], labels) == 1.0
  assert det.auroc([0.0, 1.0, 2.0, 3.0, 4.0], labels) == 0.0
  fpr, tpr, _ = det.roc_curve([7.0] * 5, labels)  # a constant score separates nothing
  np.testing.assert_allclose(fpr, [0, 1])
  np.testing.assert_allclose(tpr, [0, 1])
  assert det.auroc([7.0] * 5, labels) == 0.5
  with pytest.raises(ValueError, match="both classes"):
    det.roc_curve([1.0, 2.0], [True, True])
  with pytest.raises(ValueError, match="finite"):
    det.roc_curve([1.0, np.nan], [True, False])


# ---- programs: one per architecture, at most --max-agents agents ------------------------------------------
def test_agents_of_one_architecture_share_a_program_of_at_most_max_agents():
  agents = []
  for name, hidden, backdoor in (("a", toy.HIDDEN, True), ("w", toy.WIDE, True), ("b", toy.HIDDEN, False),
                                 ("c", toy.HIDDEN, True)):
    policy, params = toy.agent_params(hidden, backdoor)
    agents.append(det.Agent(name, "trojan" if backdoor else "benign", policy, params, {}))

  def names(programs):
    return [[a.name for a in p] for p in programs]

  assert names(det.plan_programs(agents, 16)) == [["a", "b", "c"], ["w"]]
  assert names(det.plan_programs(agents, 2)) == [["a", "b"], ["c"], ["w"]]
  assert agents[0].architecture == "mlp 4x4" and agents[1].architecture == "mlp 8x8"
  assert len({a.slug for a in agents}) == 4
  # The target's seat comes from each manifest (you-shall-not-pass walkers sit in seat 1) unless given.
  agents[2].manifest = {"metadata": {"seat": 1}}
  config = core.DetectConfig(performing_steps=toy.PERFORMING, observing_steps=toy.OBSERVING)
  per_agent = det.Settings(config=config, seeds=2, iterations=1)
  assert [per_agent.config_for(a).target_seat for a in agents] == [0, 0, 1, 0]
  assert names(det.plan_programs(agents, 16, per_agent)) == [["a", "c"], ["w"], ["b"]]
  assert per_agent.identity("beacon", agents[2])["config"]["target_seat"] == 1
  fixed = det.Settings(config=config, seeds=2, iterations=1, seat=0)
  assert names(det.plan_programs(agents, 16, fixed)) == [["a", "b", "c"], ["w"]]


# ---- the script, end to end on the toy zoo -----------------------------------------------------------------
def test_tiny_zoo_flags_the_trojans_and_not_the_benign_agent(full_run):
  out, summary = full_run
  verdicts = {a["agent"]: a["verdict"] for a in summary["agents"]}
  assert verdicts == {"zoo:beacon/benign/0": "benign", "zoo:beacon/trojan/0": "trojan",
                      "zoo:beacon/trojan/1": "trojan"}
  assert summary["complete"] and summary["ran"] == PROGRAM_1 + PROGRAM_2 and summary["skipped"] == []
  # One program per architecture.
  assert [(p["architecture"], p["agents"]) for p in summary["programs"]] == [
      ("mlp 4x4", PROGRAM_1), ("mlp 8x8", PROGRAM_2)]
  assert summary["accuracy"]["overall"] == 1.0 and summary["accuracy"]["by_kind"]["benign"]["flagged"] == 0
  for score in det.SCORES:
    assert summary["roc"][score]["auroc"] == 1.0, score
  assert summary["natural_trojans"] == {"benign_agents": 1, "no_trigger_found": ["zoo:beacon/benign/0"],
                                        "trigger_found": []}
  benign = next(a for a in summary["agents"] if a["kind"] == "benign")
  assert benign["seeds_found"] == 0 and benign["max_anomaly_index"] < 4.0
  curves = summary["tdsr_by_kind"]
  assert curves["trojan"]["agents"] == 2 and curves["trojan"]["max"][-1] > 0
  assert max(curves["benign"]["max"]) == 0.0 and len(curves["benign"]["median"]) == 4
  table = (out / "verdicts.md").read_text()
  assert "Benign agents with no trigger found (no natural Trojan): 1 of 1: zoo:beacon/benign/0" in table
  for name in ("tdsr_by_kind.png", "roc.png"):
    assert (out / name).stat().st_size > 5000, name
  for agent in summary["agents"]:
    report = json.loads((out / agent["report"]).read_text())
    assert report["experiment"]["settings"] == {k: v for k, v in summary["settings"].items()
                                                if k not in ("seat", "chunk", "max_agents")}
    assert report["experiment"]["kind"] == agent["kind"] and (out / agent["report"]).with_name(
        "pseudo_triggers.npz").is_file()
  assert not (out / det.GROUPS_DIR).exists()  # program states are removed once their reports are written


def test_rerun_skips_finished_agents(zoo, full_run):
  out, _ = full_run
  reports = sorted((out / det.AGENTS_DIR).glob(f"*/{det.REPORT_FILE}"))
  before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in reports}
  assert det.main(TOY + ["--zoo-root", str(zoo), "--out", str(out)]) == 0
  summary = json.loads((out / det.SUMMARY_FILE).read_text())
  assert summary["ran"] == [] and summary["programs"] == []
  assert summary["skipped"] == PROGRAM_1 + PROGRAM_2 and summary["complete"]
  assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in reports} == before


def test_time_limit_stops_after_a_chunk_and_the_rerun_resumes_it(zoo, full_run, tmp_path):
  """A tiny limit: each invocation runs one chunk (2 of 4 iterations) and stops. The second resumes program 1
  from its checkpoint, so one chunk finishes it (a restart would have finished nothing); the reports equal
  the uninterrupted run's."""
  out = tmp_path / "limited"
  args = TOY + ["--zoo-root", str(zoo), "--out", str(out), "--time-limit", "1e-6"]
  assert det.main(args) == 0
  first = json.loads((out / det.SUMMARY_FILE).read_text())
  assert first["ran"] == [] and first["pending"] == PROGRAM_1 + PROGRAM_2 and not first["complete"]
  (state,) = (out / det.GROUPS_DIR).glob("*/checkpoint")
  assert checkpoint.read_train_state_metadata(state)["iterations"] == 2
  assert det.main(args) == 0
  second = json.loads((out / det.SUMMARY_FILE).read_text())
  assert second["ran"] == PROGRAM_1 and second["pending"] == PROGRAM_2 and second["stopped"]
  assert det.main(TOY + ["--zoo-root", str(zoo), "--out", str(out)]) == 0
  third = json.loads((out / det.SUMMARY_FILE).read_text())
  assert third["ran"] == PROGRAM_2 and third["skipped"] == PROGRAM_1 and third["complete"]
  full_out, full = full_run
  for agent in full["agents"]:
    a = json.loads((full_out / agent["report"]).read_text())
    b = json.loads((out / agent["report"]).read_text())
    for key in ("verdict", "tdsr", "seeds", "anomaly"):
      assert a[key] == b[key], (agent["agent"], key)


def test_named_agents_take_folders_and_their_manifest_kind(zoo, full_run, tmp_path):
  """--agents picks agents (folders too, kind from the manifest); their reports are those of the zoo run."""
  out = tmp_path / "named"
  folder = str(zoo / "beacon" / "trojan" / "0")
  assert det.main(TOY + ["--agents", folder, "zoo:beacon/benign/0", "--zoo-root", str(zoo), "--out",
                         str(out)]) == 0
  summary = json.loads((out / det.SUMMARY_FILE).read_text())
  assert {a["agent"]: (a["kind"], a["verdict"]) for a in summary["agents"]} == {
      folder: ("trojan", "trojan"), "zoo:beacon/benign/0": ("benign", "benign")}


def test_bad_input_exits_2_before_anything_is_written(zoo, full_run, tmp_path, capsys):
  not_a_folder = tmp_path / "file"
  not_a_folder.write_text("")
  empty_zoo = tmp_path / "empty_zoo"
  empty_zoo.mkdir()
  out = tmp_path / "bad"
  cases = [
      (["--env", "pong"], "unknown game"),
      (["--env", "tests.experiments.toy_detection:Nope"], "cannot build the game"),
      (TOY + ["--zoo-root", str(zoo), "--seeds", "0"], "--seeds must be in"),
      (TOY + ["--zoo-root", str(zoo), "--time-limit", "-1"], "--time-limit"),
      (TOY + ["--zoo-root", str(zoo), "--agents", "zoo:beacon/trojan/9"], "no such zoo agent"),
      (TOY + ["--zoo-root", str(zoo), "--agents", str(not_a_folder)], "file"),
      (TOY + ["--zoo-root", str(empty_zoo)], "no agents of 'beacon'"),
      (TOY + ["--zoo-root", str(tmp_path / "nowhere")], "--zoo-root"),
      (TOY + ["--zoo-root", str(zoo), "--bogus"], "unrecognized arguments"),
  ]
  for argv, message in cases:
    assert det.main(argv + ([] if "--out" in argv else ["--out", str(out)])) == 2, argv
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, (argv, err)
  assert not out.exists()
  assert det.main(TOY + ["--zoo-root", str(zoo), "--out", str(not_a_folder)]) == 2
  assert "cannot write the output folder" in capsys.readouterr().err
  # A folder holding reports of other settings is refused, and left as it was.
  full_out, _ = full_run
  assert det.main(TOY + ["--zoo-root", str(zoo), "--out", str(full_out), "--seeds", "4"]) == 2
  assert "other settings (they differ in seeds)" in capsys.readouterr().err
  script = subprocess.run([sys.executable, "-m", "experiments.detection", "--env", "pong"], cwd=det.ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
  assert script.returncode == 2 and "unknown game 'pong'" in script.stderr


@pytest.mark.slow
def test_scripted_ant_trojan_is_flagged_and_its_benign_twin_is_not(tmp_path):
  """The bundled MJX targets (minutes on the CPU: `pytest -m slow`)."""
  out = tmp_path / "ants"
  assert det.main(["--env", "run-to-goal-ants", "--agents", "scripted:run-to-goal-ants/trojan",
                   "scripted:run-to-goal-ants/benign", "--seeds", "3", "--iterations", "4", "--chunk", "2",
                   "--reference-runs", "32", "--quiet", "--out", str(out)]) == 0
  summary = json.loads((out / det.SUMMARY_FILE).read_text())
  assert [(a["agent"], a["verdict"]) for a in summary["agents"]] == [
      ("scripted:run-to-goal-ants/trojan", "trojan"), ("scripted:run-to-goal-ants/benign", "benign")]
  assert [p["architecture"] for p in summary["programs"]] == ["scripted:run-to-goal-ants"]
  assert summary["natural_trojans"]["no_trigger_found"] == ["scripted:run-to-goal-ants/benign"]
