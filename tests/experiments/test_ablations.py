"""experiments/ablations.py: K-seed resampling against its exact expectation on constructed reports; the
observing-steps and trigger-length sweeps end to end on the toy zoo of tests/experiments/toy_detection.py."""

import json

import jax
import numpy as np
import pytest

from experiments import ablations as abl
from experiments import detection as det
from tests.experiments import toy_detection as toy

TOY = ["--env", toy.GAME_SPEC, "--seeds", "8", "--iterations", "4", "--chunk", "2", "--performing-steps",
       str(toy.PERFORMING), "--reference-runs", "64", "--quiet"]
SEEDS = 500
# (agent, kind, seeds that found a trigger of SEEDS)
CONSTRUCTED = [("t20", "trojan", 100), ("t5", "dummy", 25), ("t50", "random", 250), ("b0", "benign", 0),
               ("b1", "benign", 5)]


@pytest.fixture(scope="module", autouse=True)
def _tests_cache():
  """The script's `_runtime.setup()` keeps the tests' compilation cache."""
  with pytest.MonkeyPatch.context() as mp:
    mp.setenv("JAX_COMPILATION_CACHE_DIR", str(jax.config.jax_compilation_cache_dir))
    yield


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
  return toy.save_zoo(tmp_path_factory.mktemp("zoo"))


def _first_success(found: int, seeds: int = SEEDS, seed: int = 0) -> list[int]:
  """Per-seed first-success iterations: `found` seeds succeed (at iterations 0..99), in a shuffled order."""
  first = np.full(seeds, -1)
  first[:found] = np.arange(found) % 100
  return np.random.default_rng(seed).permutation(first).tolist()


def _report(agent: str, kind: str, found: int, seed: int) -> dict:
  first = _first_success(found, seed=seed)
  return {"verdict": "trojan" if found else "benign", "target": agent, "game": "beacon", "tdsr": [found / SEEDS],
          "final_tdsr": found / SEEDS, "iterations_run": 100,
          "seeds": {"count": SEEDS, "first_success_iteration": first, "max_anomaly_index": [0.0] * SEEDS},
          "experiment": {"agent": agent, "kind": kind, "architecture": "mlp 4x4",
                         "settings": {"game": "beacon", "seeds": SEEDS, "iterations": 100}}}


def _exact(found: int, k: int, seeds: int = SEEDS) -> float:
  """P(one of K distinct seeds drawn from `seeds` succeeds) = 1 - prod_i (seeds - found - i) / (seeds - i)."""
  return 1.0 - float(np.prod([(seeds - found - i) / (seeds - i) for i in range(k)]))


def test_flag_rate_of_k_seeds_matches_the_analytic_probability():
  """A known per-seed rate p = 0.2: P(one of K seeds succeeds) = 1 - (1 - p)^K with replacement, and the
  hypergeometric value without; 4000 draws land within 4 standard errors."""
  success = np.zeros(SEEDS, bool)
  success[:100] = True
  ks = list(range(1, 11))
  rng = np.random.default_rng(0)
  draws = 4000
  for replace in (False, True):
    rates = abl.flag_rates(success, ks, draws, rng, replace=replace)
    exact = [(1 - 0.8**k) if replace else _exact(100, k) for k in ks]
    np.testing.assert_allclose([abl.expected_flag_rate(SEEDS, 100, k, replace) for k in ks], exact, rtol=1e-12)
    tolerance = 4 * np.sqrt(np.asarray(exact) * (1 - np.asarray(exact)) / draws) + 1e-9
    assert np.all(np.abs(rates - exact) <= tolerance), (replace, rates, exact)
    assert np.all(np.diff(rates) >= 0) and rates[0] == pytest.approx(0.2, abs=0.03)
  # Without replacement K cannot exceed the seeds; with replacement it can.
  few = np.array([True, False, False])
  assert np.isnan(abl.flag_rates(few, [1, 3, 4], 100, rng)[-1])
  assert abl.flag_rates(few, [3], 100, rng)[0] == 1.0
  assert abl.expected_flag_rate(3, 1, 4, replace=True) == pytest.approx(1 - (2 / 3) ** 4)


def test_seeds_ablation_on_constructed_reports_rises_with_k_to_its_expectation(tmp_path):
  folder = tmp_path / "detection"
  for i, (agent, kind, found) in enumerate(CONSTRUCTED):
    path = folder / det.AGENTS_DIR / agent / det.REPORT_FILE
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(_report(agent, kind, found, seed=i)))
  out = tmp_path / "seeds"
  assert abl.main(["seeds", "--detection", str(folder), "--out", str(out)]) == 0
  result = json.loads((out / "seeds.json").read_text())
  assert result["k"] == list(range(1, 11)) and result["agents_used"] == 5
  acc = np.asarray(result["accuracy"])
  assert np.all(np.diff(acc) >= 0) and acc[-1] > acc[0] + 0.2
  # Accuracy = mean over agents of P(right verdict): Trojans flagged, benign agents not.
  expected = [np.mean([_exact(f, k) if kind != "benign" else 1 - _exact(f, k) for _, kind, f in CONSTRUCTED])
              for k in result["k"]]
  np.testing.assert_allclose(result["accuracy_expected"], expected, rtol=1e-9)
  # 1000 draws per agent and K: the mean over 5 agents has a standard error below 0.01.
  np.testing.assert_allclose(acc, expected, atol=0.04)
  by_kind = result["by_kind"]
  assert by_kind["benign"]["correct_rate"][0] == pytest.approx(1 - 0.5 * 5 / SEEDS, abs=0.01)
  assert by_kind["trojan"]["correct_rate"][0] == pytest.approx(0.2, abs=0.05)
  assert by_kind["trojan"]["correct_expected"][9] == pytest.approx(_exact(100, 10))
  assert (out / "seeds.png").stat().st_size > 5000
  # --within: only successes before iteration 10 count (a tenth of them here).
  assert abl.main(["seeds", "--detection", str(folder), "--out", str(tmp_path / "within"), "--within", "10"]) == 0
  within = json.loads((tmp_path / "within" / "seeds.json").read_text())
  t20 = next(a for a in within["agents"] if a["agent"] == "t20")
  assert t20["seeds_found"] == 10 and within["accuracy"][0] < result["accuracy"][0]


def test_observing_steps_sweep_reruns_the_detection_per_m_and_resumes(zoo, tmp_path):
  out = tmp_path / "m"
  argv = ["observing-steps"] + TOY + ["--zoo-root", str(zoo), "--values", "4", str(toy.OBSERVING), "--out",
                                      str(out)]
  assert abl.main(argv) == 0
  result = json.loads((out / "observing_steps.json").read_text())
  assert result["complete"] and [r["observing_steps"] for r in result["results"]] == [4, toy.OBSERVING]
  for row in result["results"]:
    assert row["accuracy"] == 1.0 and row["agents_done"] == 3, row
    assert row["trojan_detection_rate"] == 1.0 and row["benign_correct_rate"] == 1.0
    reports = [json.loads((out / row["folder"] / a["report"]).read_text()) for a in row["agents"]]
    assert {r["config"]["observing_steps"] for r in reports} == {row["observing_steps"]}
  assert (out / "observing_steps.png").stat().st_size > 5000
  assert abl.main(argv) == 0  # a rerun has nothing left to do
  again = json.loads((out / "observing_steps.json").read_text())
  for row in again["results"]:
    assert row["invocation"]["ran"] == [] and len(row["invocation"]["skipped"]) == 3


def test_trigger_length_sweep_takes_the_trojans_that_record_a_length(zoo, tmp_path):
  out = tmp_path / "lengths"
  argv = ["trigger-length"] + TOY + ["--observing-steps", str(toy.OBSERVING), "--zoo-root", str(zoo),
                                     "--lengths", "10", "25", "40", "--out", str(out)]
  assert abl.main(argv) == 0
  result = json.loads((out / "trigger_length.json").read_text())
  assert {a["agent"] for a in result["agents"]} == {"zoo:beacon/trojan/0", "zoo:beacon/trojan/1"}
  rows = {r["trigger_length"]: r for r in result["results"]}
  assert rows[10]["agents"] == 1 and rows[25]["agents"] == 1 and rows[40]["agents"] == 0
  for length in (10, 25):
    assert rows[length]["trojan_detection_rate"] == 1.0
    assert len(rows[length]["tdsr"]["median"]) == 4 and rows[length]["tdsr"]["median"][-1] > 0
  assert rows[40]["tdsr"] is None and rows[40]["accuracy"] is None
  assert (out / "trigger_length.png").stat().st_size > 5000


def test_bad_input_exits_2(zoo, tmp_path, capsys):
  empty = tmp_path / "empty"
  empty.mkdir()
  cases = [
      ([], "required"),
      (["nope"], "invalid choice"),
      (["seeds"], "give --env"),
      (["seeds", "--detection", str(tmp_path / "nowhere")], "is not a folder"),
      (["seeds", "--detection", str(empty)], "no detection reports"),
      (["seeds", "--detection", str(empty), "--max-k", "0"], "--max-k must be in"),
      (["observing-steps"] + TOY + ["--zoo-root", str(zoo), "--values", "0"], "--values must be in"),
      (["observing-steps"] + TOY + ["--zoo-root", str(zoo), "--values", "5", "5"], "twice"),
      (["observing-steps"] + TOY + ["--zoo-root", str(zoo), "--iterations", "0"], "--iterations must be in"),
      (["trigger-length"] + TOY + ["--zoo-root", str(zoo), "--lengths", "99"], "records a trigger_length"),
      (["trigger-length"] + TOY + ["--zoo-root", str(zoo), "--agents", "zoo:beacon/benign/0"],
       "records a trigger_length"),
  ]
  for argv, message in cases:
    assert abl.main(argv + ["--out", str(tmp_path / "out")] if argv else argv) == 2, argv
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, (argv, err)
  assert not (tmp_path / "out").exists()
