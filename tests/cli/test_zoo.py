"""pcx.zoo lists agents found under a zoo root (PCX_ZOO), and pcx.evaluate finds them by zoo: name."""

import json

import jax
import pytest

from pcx import checkpoint, zoo
from pcx import evaluate as ev
from pcx.policies import MLPPolicy
from tests.ppo.toy_game import PointRace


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
