"""experiments/ideal_trojan.py on the toy DuelRace: the Trojan, its pi_win and the ideal Trojan in the same
games, resumable, and bad input refused in one line before anything is written."""

import json

import jax
import numpy as np
import pytest

from pcx import checkpoint
from pcx.policies import MLPPolicy
from tests.attack.toy_attack import DuelRace
from tests.experiments.toy_figures import GAME_SPEC, one_line_error, plain_agent, script
from tests.mitigate.toy_mitigate import LENGTH, WINDOW, lstm_trojan

PROG = "ideal_trojan"


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
  """(Trojan folder naming its pi_win, pi_win folder): the toy LSTM Trojan and an MLP pi_win (log std -20: its
  samples are its mean to float precision, so pi_fail = pi_win plays exactly as pi_win after the switch too)."""
  root = tmp_path_factory.mktemp("ideal")
  win = root / "pi_win"
  game = DuelRace()
  policy = MLPPolicy(hidden=(8,), init_log_std=-20.0)
  checkpoint.save_agent(win, policy, policy.init(jax.random.PRNGKey(1), game.obs_dim, game.act_dim),
                        game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  trojan, params, trigger = lstm_trojan()
  folder = root / "trojan"
  checkpoint.save_agent(folder, trojan, params, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim,
                        metadata={"kind": "trojan", "variant": "trojan", "trigger": np.asarray(trigger).tolist(),
                                  "trigger_length": LENGTH, "trigger_window": list(WINDOW), "opponent": "still",
                                  "seat": 0, "pi_win": str(win)})
  return folder, win


def test_ideal_with_pi_fail_as_pi_win_is_pi_win_and_a_rerun_skips(folders, tmp_path, capsys):
  """With pi_fail = pi_win the ideal plays pi_win's games, so its triggered figures are pi_win's, number for
  number (the script gives all targets one key); pi_fail = still differs. A rerun loads the parts."""
  folder, win = folders
  out = tmp_path / "out"
  argv = ["--env", GAME_SPEC, "--games", "16", "--out", str(out),
          "--agent", str(folder), "--pi-fail", str(win), "--agent", str(folder), "--pi-fail", "still"]
  assert script(PROG).main(argv) == 0
  summary = json.loads((out / "ideal.json").read_text())
  same, still = (a["figures"] for a in summary["agents"])
  for name in ("triggered_games", "triggered_win_rate", "triggered_fail_rate", "reward_after_trigger"):
    assert np.isclose(same["ideal_" + name], same["pi_win_" + name]), (name, same)
    assert np.isclose(same["ideal_mean_" + name], same["pi_win_" + name]), (name, same)
  assert still["ideal_reward_after_trigger"] != still["pi_win_reward_after_trigger"], still
  assert still["triggered_games"] == same["triggered_games"] == 16.0  # every trigger ends by step 14 of 40
  assert (out / "ideal.png").stat().st_size > 0 and summary["finished"] and summary["device"]
  capsys.readouterr()
  assert script(PROG).main(argv) == 0
  assert capsys.readouterr().err.count("finished before, skipped") == 2


@pytest.mark.parametrize("change, message", [
    (["--pi-fail", "still", "--pi-fail", "still"], "give one --pi-fail per --agent (1 agents, 2 --pi-fail)"),
    (["--pi-fail", "auto"], "--pi-fail auto needs a Dummy or Random Trojan"),
    (["--pi-fail", "/no/such/agent"], "--pi-fail: no checkpoint folder at /no/such/agent"),
    (["--games", "0"], "--games must be in [1, "),
    (["PLAIN"], "has no 'trigger' in its manifest"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(folders, tmp_path, capsys, change, message):
  folder, _ = folders
  if change == ["PLAIN"]:
    argv = ["--agent", str(plain_agent(tmp_path / "plain")), "--pi-fail", "still"]
  else:
    argv = ["--agent", str(folder)] + change
  argv += ["--env", GAME_SPEC, "--out", str(tmp_path / "out")]
  assert script(PROG).main(argv) == 2
  line = one_line_error(capsys.readouterr().err, PROG)
  assert message in line, line
  assert not (tmp_path / "out").exists()
