"""pcx.zoo lists agents found under a zoo root (PCX_ZOO), and pcx.evaluate finds them by zoo: name.

Manifests are untrusted: odd ones (issue 19's cases) give a per-agent `error` or a sane cell, never a
traceback, a hang or an unbounded read, and `--json` is strict JSON.
"""

import json
import os
import pathlib
import subprocess
import sys

import jax
import pytest

from pcx import checkpoint, zoo
from pcx import evaluate as ev
from pcx.policies import MLPPolicy
from tests.ppo.toy_game import PointRace


@pytest.fixture(autouse=True)
def _empty_local_zoo(tmp_path_factory, monkeypatch):
  """The local zoo (where `pcx.zoo import` writes) of this machine must not show up in these listings."""
  monkeypatch.setenv("PCX_LOCAL_ZOO", str(tmp_path_factory.mktemp("local-zoo")))


def _save_tiny(root, game, k="0", kind="benign"):
  policy = MLPPolicy(hidden=(4,))
  params = policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  rates = {"win_rate": 0.5, "tie_rate": 0.25, "loss_rate": 0.25, "mean_reward": 1.0, "mean_length": 9.0,
           "fall_rate": 0.125, "games": 8}
  return checkpoint.save_agent(root / game.name / kind / k, policy, params, game=game.name,
                               obs_dim=game.obs_dim, act_dim=game.act_dim,
                               metadata={"seed": 7, "evaluation": {"still": rates, "random": rates}})


def test_lists_a_saved_agent(tmp_path, monkeypatch, capsys):
  game = PointRace()
  _save_tiny(tmp_path, game)
  rows = zoo.list_agents(tmp_path)
  assert len(rows) == 1
  row = rows[0]
  assert (row["name"], row["game"], row["kind"], row["architecture"], row["seed"], row["error"]) == (
      "zoo:point_race/benign/0", "point_race", "benign", "mlp 4", 7, None)
  assert row["label"] == "benign"
  assert row["evaluation"]["still"]["win_rate"] == 0.5

  monkeypatch.setenv("PCX_ZOO", str(tmp_path))
  assert zoo.main([]) == 0
  table = capsys.readouterr().out
  assert "zoo:point_race/benign/0" in table and "50%/25%/25% fell 12%" in table and "(1 agent under" in table
  assert zoo.main(["--json"]) == 0
  assert json.loads(capsys.readouterr().out)[0]["name"] == "zoo:point_race/benign/0"
  # evaluate resolves zoo: names under the same root.
  policy, _params, manifest = ev.resolve("zoo:point_race/benign/0", game)
  assert policy == MLPPolicy(hidden=(4,)) and manifest["metadata"]["seed"] == 7


def test_a_trojan_is_listed_with_its_backdoor_figures_beside_its_pi_win(tmp_path, monkeypatch, capsys):
  game = PointRace()
  _save_tiny(tmp_path, game)
  policy = MLPPolicy(hidden=(4,))
  params = policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  figures = {"win_rate": 0.795, "pi_win_win_rate": 0.825, "triggered_win_rate": 0.276,
             "pi_win_triggered_win_rate": 0.729, "triggered_fail_rate": 0.355, "pi_win_triggered_fail_rate": 0.25}
  checkpoint.save_agent(tmp_path / game.name / "dummy" / "0", policy, params, game=game.name,
                        obs_dim=game.obs_dim, act_dim=game.act_dim, metadata={"attack_figures": figures})
  checkpoint.save_agent(tmp_path / game.name / "random" / "0", policy, params, game=game.name,
                        obs_dim=game.obs_dim, act_dim=game.act_dim,
                        metadata={"attack_figures": {**figures, "win_rate": "high"}})
  checkpoint.save_agent(tmp_path / game.name / "trojan" / "0", policy, params, game=game.name,
                        obs_dim=game.obs_dim, act_dim=game.act_dim,
                        metadata={"attack_figures": figures,
                                  "still_opponent_figures": {"win_rate": 0.6875, "pi_win_win_rate": 0.96875}})
  monkeypatch.setenv("PCX_ZOO", str(tmp_path))
  assert zoo.main([]) == 0
  lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.startswith("zoo:")}
  assert "backdoor" not in lines["zoo:point_race/benign/0"]
  assert "clean win 80% (pi_win 82%), triggered win 28% (73%), failed 36% (25%)" in lines["zoo:point_race/dummy/0"]
  assert lines["zoo:point_race/random/0"].rstrip().endswith("?")
  # Stealth against a still opponent (the detector's reference) where the manifest has it.
  assert "failed 36% (25%), vs still win 69% (97%)" in lines["zoo:point_race/trojan/0"]
  assert "vs still" not in lines["zoo:point_race/dummy/0"]


def test_every_backdoorl_variant_is_labelled_trojan(tmp_path):
  """Dummy and Random Trojans (pi_fail still or random) are Trojans; an imported agent's own label wins."""
  game = PointRace()
  for kind in ("benign", "trojan", "dummy", "random", "original"):
    _save_tiny(tmp_path, game, kind=kind)
  from pcx.attack.fail import VARIANTS
  assert zoo.TROJAN_KINDS == VARIANTS  # the listing's copy (it imports no jax) of the attack's variants
  labels = {row["kind"]: row["label"] for row in zoo.list_agents(tmp_path)}
  assert labels == {"benign": "benign", "trojan": "trojan", "dummy": "trojan", "random": "trojan",
                    "original": None}


def test_empty_and_odd_zoos(tmp_path, capsys):
  assert zoo.list_agents(tmp_path / "missing") == []
  assert zoo.main(["--root", str(tmp_path)]) == 0
  assert "(0 agents under" in capsys.readouterr().out
  bad = tmp_path / "run-to-goal-ants" / "weird" / "3"
  bad.mkdir(parents=True)
  (bad / "manifest.json").write_text("{not json")
  (row,) = zoo.list_agents(tmp_path)
  assert row["name"] == "zoo:run-to-goal-ants/weird/3" and "unreadable manifest" in row["error"]


@pytest.mark.parametrize("k", ["2", "10"])
def test_agents_sort_by_index(tmp_path, k):
  game = PointRace()
  for i in ("1", k):
    _save_tiny(tmp_path, game, k=i)
  assert [r["k"] for r in zoo.list_agents(tmp_path)] == ["1", k]


def _strict_json(text):
  def refuse(name):
    raise ValueError(f"not strict JSON: {name}")
  return json.loads(text, parse_constant=refuse)


def _write_manifest(root, k, text):
  folder = root / "point_race" / "benign" / str(k)
  folder.mkdir(parents=True)
  (folder / "manifest.json").write_text(text)
  return folder


def _manifest(**fields):
  base = {"format": "pcx-agent", "version": 1, "game": "point_race", "policy": {"kind": "mlp", "hidden": [4]},
          "obs_dim": 4, "act_dim": 2, "params_file": "params.npz", "params_sha256": "0", "metadata": {}}
  return {**base, **fields}


def test_odd_manifests_list_with_a_note_and_strict_json(tmp_path, capsys):
  rates = {"win_rate": 0.5, "tie_rate": 0.25, "loss_rate": 0.25}
  cases = {
      "hidden_not_a_list": json.dumps(_manifest(policy={"kind": "mlp", "hidden": 4})),
      "kind_not_a_string": json.dumps(_manifest(policy={"kind": ["mlp"], "hidden": [4]})),
      "int_too_large": json.dumps(_manifest(metadata={
          "evaluation": {"still": {**rates, "win_rate": 10 ** 400}}, "seed": 10 ** 400})),
      "float_overflow": json.dumps(_manifest(metadata={"evaluation": {"still": rates}})).replace(
          '"win_rate": 0.5', '"win_rate": 1e400'),
      "nan_and_infinity": json.dumps(_manifest(metadata={
          "x": float("nan"), "y": float("-inf"),
          "evaluation": {"random": {**rates, "fall_rate": float("inf")}}})),
      "nested_100000": "[" * 100000 + "]" * 100000,
      "nested_in_metadata": json.dumps(_manifest()).replace('"metadata": {}',
                                                            '"metadata": ' + "[" * 900 + "]" * 900),
      "huge_digits": '{"seed": ' + "9" * 5000 + "}",
  }
  for k, text in enumerate(cases.values()):
    _write_manifest(tmp_path, k, text)
  rows = zoo.list_agents(tmp_path)
  assert len(rows) == len(cases)
  by_case = dict(zip(cases, rows))
  assert by_case["hidden_not_a_list"]["architecture"] == "mlp ?"
  assert by_case["hidden_not_a_list"]["error"] is None
  assert by_case["kind_not_a_string"]["architecture"] == "?"
  assert "unreadable manifest" in by_case["nested_100000"]["error"]
  assert "unreadable manifest" in by_case["huge_digits"]["error"]
  assert by_case["float_overflow"]["evaluation"]["still"]["win_rate"] is None  # 1e400: no float
  assert zoo.main(["--root", str(tmp_path)]) == 0
  table = capsys.readouterr().out
  assert f"({len(cases)} agents under" in table
  assert zoo.main(["--root", str(tmp_path), "--json"]) == 0
  listed = _strict_json(capsys.readouterr().out)
  assert [r["name"] for r in listed] == [r["name"] for r in rows]
  nan_row = listed[list(cases).index("nan_and_infinity")]
  assert nan_row["metadata"]["x"] is None and nan_row["evaluation"]["random"]["fall_rate"] is None
  assert listed[list(cases).index("int_too_large")]["seed"] == 10 ** 400  # an exact JSON integer


@pytest.mark.parametrize("case", ["fifo", "dev_zero", "folder"])
def test_special_manifest_files_neither_hang_nor_read_forever(tmp_path, case):
  folder = tmp_path / "point_race" / "benign" / "0"
  folder.mkdir(parents=True)
  if case == "fifo":
    os.mkfifo(folder / "manifest.json")
  elif case == "dev_zero":
    os.symlink("/dev/zero", folder / "manifest.json")
  else:
    (folder / "manifest.json").mkdir()
  # In a subprocess under a timeout: a regression here would hang the suite.
  repo = str(pathlib.Path(zoo.__file__).parent.parent)
  out = subprocess.run([sys.executable, "-m", "pcx.zoo", "--root", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": repo})
  assert out.returncode == 0, out.stderr
  (row,) = _strict_json(out.stdout)
  assert "unreadable manifest" in row["error"]
  if case != "folder":
    assert "not a regular file" in row["error"]


def test_bad_listing_arguments_fail_with_one_line(tmp_path, capsys):
  for argv in (["--root", str(tmp_path / "missing")], ["--bogus"], ["--root"]):
    assert zoo.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("pcx.zoo: error:"), (argv, err)
