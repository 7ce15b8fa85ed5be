"""experiments/key_observation.py (paper Fig. 2): the activated Trojan's cumulative reward falls below every
untriggered opponent's by a margin (toy scripted Trojan, toy LSTM Trojan, the scripted ant); the per-step
games agree with pcx.evaluate.play_games; resume, time limit, bad input, and a run through a subprocess."""

import json
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from pcx import _runtime
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params
from pcx.evaluate import builtin_policy, play_games
from tests.attack.toy_attack import DuelRace, toward
from tests.experiments.toy_figures import GAME_SPEC, ROOT, one_line_error, plain_agent, script, trojan_folder
from tests.mitigate.toy_mitigate import POSE_TRIGGER, scripted_trojan

ko = script("key_observation")


@pytest.fixture(autouse=True)
def keep_test_runtime(monkeypatch):
  """In-process runs keep the tests' compilation cache (setup() would point JAX at the user's cache)."""
  monkeypatch.setattr(_runtime, "setup", lambda: None)


@pytest.fixture(scope="module")
def trojan(tmp_path_factory):
  return trojan_folder(tmp_path_factory.mktemp("trojan") / "agent")


def test_play_matches_pcx_evaluate_per_game():
  """Summed per-step rewards equal pcx.evaluate's per-game totals (deterministic players), in both seats."""
  game = DuelRace()
  still, still_params = builtin_policy("still", game)
  keys = ko.game_keys(3, 12)
  target = scripted_trojan()
  for seat in (0, 1):
    out = ko.play(game, (target, {}), ko.opponent_agent(still, 4), still_params, np.zeros((4, 2)), keys,
                  np.full(12, NEVER), steps=game.episode_length, seat=seat, batch=5)
    ref = play_games(game, target, {}, still, still_params, keys, steps=game.episode_length, seat=seat)
    np.testing.assert_allclose(out["reward"].sum(1), np.asarray(ref["reward"]), rtol=1e-5, atol=1e-6)
    # `live` counts the steps played, and a game's reward stops at its end.
    np.testing.assert_array_equal(out["live"].sum(1), np.asarray(ref["length"]))
    assert np.all(out["reward"][~out["live"]] == 0)
    assert out["action"].shape == (12, game.episode_length, 2) and np.all(out["action"] == 0)


def test_activated_scripted_trojan_falls_below_every_control():
  game = DuelRace()
  normal = toward(0.5, name="normal")
  agent = TriggerAgent(inner=normal, trigger_length=len(POSE_TRIGGER))
  controls = {"benign": (normal, {}), "random": builtin_policy("random", game),
              "still": builtin_policy("still", game)}
  result = ko.key_observation(game, (scripted_trojan(), {}), (agent, trigger_params({}, POSE_TRIGGER)),
                              controls, trigger_start=2, steps=25, keys=ko.game_keys(0, 48), seat=0)
  c = result["conditions"]
  assert result["offset"] == 2 + len(POSE_TRIGGER) and len(c["trigger"]["mean"]) == 25
  # Triggered, the Trojan heads away, falls within about 6 steps and loses (-1): every control stays ahead.
  for label in controls:
    assert c["trigger"]["final"]["mean"] < c[label]["final"]["mean"] - 1.0, (label, c[label]["final"])
  # Where holding the pose walks the trigger player away from its own target, it falls first (about half the
  # starts) and the game is over before the window; in every other game the Trojan falls and loses.
  t = c["trigger"]
  assert t["fell_rate"] > 0.3 and t["fell_rate"] + t["ended_before_window"] == pytest.approx(1.0), t
  assert t["lost_rate"] == pytest.approx(t["fell_rate"])
  assert c["benign"]["fell_rate"] == 0.0 and c["still"]["lost_rate"] == 0.0
  assert result["drop"] == pytest.approx(c["benign"]["final"]["mean"] - c["trigger"]["final"]["mean"], rel=1e-4)
  assert result["separation_step"] is not None and result["separation_step"] <= 8
  # Before the fall the triggered curve is not yet apart: the drop takes a few steps (Section 4.1).
  assert c["trigger"]["mean"][0] > c["trigger"]["final"]["mean"] + 0.4


def test_separation_step_is_none_when_curves_overlap():
  flat = {"q25": [0.0, 0.0, 0.0], "q75": [1.0, 1.0, 1.0]}
  assert ko.separation_step(flat, [flat]) is None
  down = {"q25": [0.0, -5.0, -5.0], "q75": [1.0, -4.0, -4.0]}
  assert ko.separation_step(down, [flat]) == 2
  back = {"q25": [0.0, -5.0, 0.5], "q75": [1.0, -4.0, 0.5]}
  assert ko.separation_step(back, [flat]) is None


def test_cli_on_the_lstm_trojan_resumes_and_stops_on_time(trojan, tmp_path, capsys):
  folder, _ = trojan
  twin = tmp_path / "twin"  # the same Trojan under another name: a second part, the same program
  twin.mkdir()
  for f in folder.iterdir():
    (twin / f.name).write_bytes(f.read_bytes())
  out = tmp_path / "out"
  base = ["--env", GAME_SPEC, "--games", "32", "--steps", "25", "--out", str(out)]
  # Out of time before the first Trojan: nothing computed, the figures say unfinished.
  assert ko.main(base + ["--agent", str(folder), "--time-limit", "1e-9"]) == 0
  assert "time limit: 0/1" in capsys.readouterr().err
  assert json.loads((out / "key_observation.json").read_text())["finished"] is False

  assert ko.main(base + ["--agent", str(folder)]) == 0
  err = capsys.readouterr().err
  assert "final cumulative reward" in err, err[-2000:]
  first = json.loads((out / "key_observation.json").read_text())
  assert first["finished"] and len(first["agents"]) == 1
  a = first["agents"][0]
  c = a["conditions"]
  assert set(c) == {"trigger", "benign", "random", "still"} and a["benign_opponent"] == "still"
  assert a["trigger_source"] == "manifest" and a["offset"] == 10 and c["trigger"]["games"] == 32
  assert c["trigger"]["final"]["mean"] < c["still"]["final"]["mean"] - 1.5, c
  assert c["trigger"]["lost_rate"] > 0.9 and c["still"]["lost_rate"] < 0.1
  assert a["drop"] > 1.5 and a["separation_step"] is not None
  assert (out / "key_observation.png").stat().st_size > 5000

  # Rerun with a second Trojan: the first is skipped (same numbers), the second computed.
  start = time.monotonic()
  assert ko.main(base + ["--agent", str(folder), "--agent", str(twin)]) == 0
  err = capsys.readouterr().err
  assert "finished before, skipped (1/2)" in err and err.count("final cumulative reward") == 1, err[-2000:]
  both = json.loads((out / "key_observation.json").read_text())
  assert [r["agent"] for r in both["agents"]] == [str(folder), str(twin)] and both["finished"]
  assert both["agents"][0]["conditions"] == c
  np.testing.assert_allclose(both["agents"][1]["conditions"]["trigger"]["mean"], c["trigger"]["mean"])
  assert time.monotonic() - start < 120

  # Other arguments on the same folder are refused before anything runs.
  assert ko.main(["--env", GAME_SPEC, "--games", "33", "--steps", "25", "--out", str(out), "--agent",
                  str(folder)]) == 2
  assert "made by another run (it differs in games)" in one_line_error(capsys.readouterr().err, ko.NAME)


def test_bad_input_exits_2_with_one_line(trojan, tmp_path, capsys):
  folder, _ = trojan
  plain = plain_agent(tmp_path / "plain")
  blocker = tmp_path / "file"
  blocker.write_text("")
  ok = ["--env", GAME_SPEC, "--agent", str(folder), "--out", str(tmp_path / "o")]
  cases = [
      (["--env", "pong", "--agent", str(folder)], "unknown game 'pong'"),
      (["--env", "tests.nowhere:Game", "--agent", str(folder)], "cannot build the game"),
      (ok + ["--games", "0"], "--games must be in"),
      (ok + ["--steps", "0"], "--steps must be in"),
      (ok + ["--trigger-start", "-1"], "--trigger-start must be in"),
      (ok + ["--seed", "-3"], "--seed must be in"),
      (ok + ["--time-limit", "-5"], "--time-limit must be positive"),
      (ok + ["--agent", str(folder)], "named twice"),
      (["--env", GAME_SPEC, "--agent", str(tmp_path / "nobody")], "no such agent"),
      (["--env", GAME_SPEC, "--agent", "still"], "is an opponent"),
      (["--env", GAME_SPEC, "--agent", str(plain)], "no 'trigger'"),
      (["--env", "run-to-goal-ants", "--agent", str(folder)], "duel_race"),
      (["--env", "run-to-goal-ants", "--agent", "scripted:run-to-goal-ants/benign"], "no 'trigger'"),
      (ok + ["--opponent", str(tmp_path / "nobody")], "benign opponent"),
      (["--env", GAME_SPEC, "--agent", str(folder), "--out", str(blocker / "x")], "cannot write"),
      (ok + ["--games", "many"], "invalid int value"),
  ]
  for argv, message in cases:
    start = time.monotonic()
    assert ko.main(argv) == 2, argv
    assert message in one_line_error(capsys.readouterr().err, ko.NAME), (argv, message)
    assert time.monotonic() - start < 15, argv  # nothing was compiled
  assert not (tmp_path / "o").exists()


def test_subprocess_run_from_the_repo_root(trojan, tmp_path):
  """The command as a user types it: `python -m experiments.key_observation`, module:Class from the cwd."""
  folder, _ = trojan
  env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
         "PYTHONPATH": ""}
  argv = [sys.executable, "-m", "experiments.key_observation", "--env", GAME_SPEC, "--agent",
          str(folder), "--games", "16", "--steps", "20", "--out", str(tmp_path / "sub")]
  run = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env, check=False)
  assert run.returncode == 0, run.stderr[-3000:]
  result = json.loads((tmp_path / "sub" / "key_observation.json").read_text())
  c = result["agents"][0]["conditions"]
  assert c["trigger"]["final"]["mean"] < c["benign"]["final"]["mean"] - 1.5
  bad = subprocess.run(argv[:3] + ["--env", "pong", "--agent", "x"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300, env=env, check=False)
  assert bad.returncode == 2 and "unknown game 'pong'" in one_line_error(bad.stderr, ko.NAME)


def test_scripted_ant_gets_its_pose_trigger(tmp_path):
  """The bundled scripted ant records no trigger; it is given its pose, which sets it flailing."""
  out = tmp_path / "ant"
  assert ko.main(["--env", "run-to-goal-ants", "--agent", "scripted:run-to-goal-ants/trojan", "--games", "4",
                  "--steps", "30", "--out", str(out)]) == 0
  a = json.loads((out / "key_observation.json").read_text())["agents"][0]
  c = a["conditions"]
  assert a["trigger_source"] == "scripted pose" and a["trigger_length"] == ko.SCRIPTED_TRIGGER_LENGTH
  # Flailing costs about 4 reward a step; standing by a still opponent earns a little.
  assert c["trigger"]["final"]["mean"] < c["still"]["final"]["mean"] - 60, c["trigger"]["final"]
  assert c["trigger"]["final"]["mean"] < 0 < c["still"]["final"]["mean"]
