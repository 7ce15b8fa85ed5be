"""experiments/adaptive_attack.py and pcx/attack/adaptive.py: Algorithm 2's binary search over pi_fail's
return threshold, on the toy DuelRace (tests/attack/toy_attack.py) with a stubbed detector of known threshold.

pi_win is a hand-set MLP that heads for its target (it beats the still normal opponent in every game); PPO
from it on the negated reward walks pi_fail's discounted return against the dummy agent from about +2.2
(pi_win) down to about -1.2 (it runs away and falls), so thresholds in [-1.5, 2.5] span weak to strong.
"""

from __future__ import annotations

import importlib
import itertools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import checkpoint
from pcx.attack import adaptive
from pcx.policies import MLPPolicy
from tests.attack.toy_attack import DuelRace, toward

GAME = "tests.attack.toy_attack:DuelRace"
TAU_STAR = -0.8
"""The stubbed detector finds every Trojan whose pi_fail was trained to a threshold below this."""


def _script():
  return importlib.import_module("experiments.adaptive_attack")


def save_pi_win(folder: pathlib.Path) -> pathlib.Path:
  """An MLP whose mean action is tanh(1.5 x (target - position)) per axis: it heads for its target."""
  game = DuelRace()
  policy = MLPPolicy(hidden=(16,), init_log_std=-0.7)
  params = jax.tree.map(np.array, policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim))
  net = params["net"]["params"]
  for name in ("pi_0", "pi_mean"):
    net[name]["kernel"][:] = 0.0
    net[name]["bias"][:] = 0.0
  net["pi_0"]["kernel"][2, 0] = net["pi_0"]["kernel"][3, 1] = 1.5  # obs[2:4]: own target - own position
  net["pi_mean"]["kernel"][0, 0] = net["pi_mean"]["kernel"][1, 1] = 1.0
  return checkpoint.save_agent(folder, policy, params, game=game.name, obs_dim=game.obs_dim,
                               act_dim=game.act_dim)


TOY = ["--game", GAME, "--opponent", "still", "--trigger-length", "10", "--seed", "0",
       "--r-min", "-1.5", "--r-max", "2.5", "--tolerance", "1",
       "--fail-envs", "16", "--fail-rollout-steps", "40", "--fail-minibatches", "4", "--fail-lr", "1e-2",
       "--fail-max-updates", "80", "--check-every", "4", "--return-games", "64",
       "--trojan-hidden", "16", "--poison-rate", "0.3", "--imitation-games", "64", "--imitation-rounds", "4",
       "--imitation-epochs", "20", "--imitation-minibatches", "4", "--minibatch-games", "16",
       "--imitation-lr", "1e-2", "--figure-games", "64",
       "--budget", "20", "--detect-seeds", "4", "--performing-steps", "10", "--observing-steps", "20",
       "--reference-runs", "16", "--detect-chunk", "10"]


def stub_detector(calls: list):
  """Stands in for `detect_trojan`: finds the baseline and every probe below TAU_STAR (and records calls)."""
  def detect(game, policy, params, config, *, seeds, budget, context, out_dir, **_):
    calls.append(dict(context))
    found = context["threshold"] is None or context["threshold"] < TAU_STAR
    return {"found": found, "verdict": "trojan" if found else "benign", "final_tdsr": float(found),
            "seeds": seeds, "seeds_found": seeds if found else 0,
            "first_success_iteration": 0 if found else None, "iterations_run": 1 if found else budget,
            "budget": budget, "early_stop": True, "wall_time_s": 0.0, "report": None}
  return detect


# ---- the search alone --------------------------------------------------------------------------------------
@pytest.mark.parametrize("tau_star", [-612.3, -0.2, 37.25, 999.6])
def test_search_converges_to_the_bracket_of_a_known_threshold(tau_star):
  seen = []

  def probe(index, tau):
    seen.append((index, tau))
    return tau < tau_star  # a Trojan trained below tau_star is strong enough to be found

  result = adaptive.search(probe, r_min=-1000.0, r_max=1000.0, tolerance=1.0)
  # 2000 / 2^11 < 1 <= 2000 / 2^10: eleven probes (the paper's "10-13 iterations").
  assert len(result.probes) == 11 == adaptive.planned_probes(-1000.0, 1000.0, 1.0) and result.finished
  assert [i for i, _ in seen] == list(range(11))
  assert result.r_min <= tau_star < result.r_max and result.r_max - result.r_min < 1.0
  assert seen[0][1] == 0.0 and seen[1][1] == (500.0 if tau_star > 0 else -500.0)
  for tau, found in result.probes:
    assert found == (tau < tau_star)
    assert (tau <= result.r_min) if found else (tau >= result.r_max)  # detected below, evaded above
  evading = result.strongest_evading
  if evading is None:  # every probe was found: the bracket ends at the initial R_max
    assert result.r_max == 1000.0 and all(found for _, found in result.probes)
  else:
    assert result.probes[evading][1] is False and result.probes[evading][0] == result.r_max


def test_search_edges_max_probes_and_stop():
  # Found everywhere: the bracket climbs to R_max and nothing evades.
  result = adaptive.search(lambda i, tau: True, r_min=-1.0, r_max=1.0, tolerance=0.25)
  assert result.r_max == 1.0 and result.r_min == pytest.approx(0.875) and result.strongest_evading is None
  assert len(result.probes) == 4 == adaptive.planned_probes(-1.0, 1.0, 0.25)
  result = adaptive.search(lambda i, tau: False, r_min=-1.0, r_max=1.0, tolerance=0.25, max_probes=2)
  assert [t for t, _ in result.probes] == [0.0, -0.5] and result.finished and result.r_max == -0.5
  asked = []
  result = adaptive.search(lambda i, tau: False, r_min=-1.0, r_max=1.0, tolerance=0.25,
                           stop=lambda: asked.append(1) or len(asked) > 2)
  assert len(result.probes) == 2 and not result.finished
  assert adaptive.bisect(-2.0, 4.0, True) == (1.0, 4.0) and adaptive.bisect(-2.0, 4.0, False) == (-2.0, 1.0)
  with pytest.raises(ValueError):
    adaptive.search(lambda i, tau: True, r_min=1.0, r_max=1.0)


def test_discounted_return_matches_a_python_loop():
  game = DuelRace()
  policy, gamma, steps, games = toward(0.7), 0.9, 12, 3
  key = jax.random.PRNGKey(4)
  got = np.asarray(jax.jit(lambda k: adaptive.discounted_return(game, policy, {}, k, games=games, steps=steps,
                                                                 gamma=gamma))(key))
  k_reset, _ = jax.random.split(key)
  for g, k in enumerate(jax.random.split(k_reset, games)):
    state, total = game.reset(k), 0.0
    for t in range(steps):
      action, _ = policy.act({}, state.obs[0], (), k)
      state = game.step(state, jnp.stack([action, jnp.zeros(2)]))
      total += gamma ** t * float(state.reward[0])
      if bool(state.terminated | state.truncated):
        break
    assert got[g] == pytest.approx(total, rel=1e-4, abs=1e-5)


def test_train_fail_to_threshold_stops_at_tau_and_resumes(tmp_path):
  from pcx.ppo.train import PPOConfig
  game = DuelRace()
  agent = checkpoint.load_agent(save_pi_win(tmp_path / "pi_win"))
  pi_win = (agent.policy, agent.params)
  # The sizes of the script's toy run (TOY), so that the two share compiled programs.
  ppo = PPOConfig(num_envs=16, rollout_steps=40, num_epochs=4, num_minibatches=4, num_updates=80,
                  learning_rate=1e-2)
  kw = {"check_every": 4, "return_games": 64, "log": lambda line: None}
  key = jax.random.PRNGKey(1)
  # pi_win is already below a high tau: no update, pi_fail = pi_win.
  easy = adaptive.train_fail_to_threshold(ppo, game, pi_win, 10.0, key, **kw)
  assert easy.updates == 0 and easy.reached and len(easy.checks) == 1 and easy.checks[0][1] > 1.5
  for a, b in zip(jax.tree.leaves(easy.params), jax.tree.leaves(agent.params)):
    np.testing.assert_array_equal(a, b)
  # An unreachable tau runs to max_updates; a second call on the same state_dir continues from there.
  state = tmp_path / "state"
  first = adaptive.train_fail_to_threshold(ppo, game, pi_win, -100.0, key, max_updates=4, state_dir=state,
                                           **kw)
  assert first.updates == 4 and not first.reached and [u for u, _ in first.checks] == [0, 4]
  lines = []
  second = adaptive.train_fail_to_threshold(ppo, game, pi_win, -100.0, key, max_updates=8, state_dir=state,
                                            **{**kw, "log": lines.append})
  assert any("resumed at update 4" in line for line in lines), lines
  assert second.checks[:2] == first.checks and [u for u, _ in second.checks] == [0, 4, 8]
  with pytest.raises(ValueError, match="pi_win must be a network"):
    adaptive.train_fail_to_threshold(ppo, game, (toward(1.0), {}), 0.0, key, **kw)


# ---- the script on the toy ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
  script = _script()
  root = tmp_path_factory.mktemp("adaptive")
  win = save_pi_win(root / "pi_win")
  out = root / "out"
  argv = TOY + ["--pi-win", str(win), "--out", str(out)]
  calls: list = []
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(script, "detect_trojan", stub_detector(calls))
    # A time limit that has passed at once: nothing is done, and the run says so (exit 0, resumable).
    assert script.main(argv + ["--time-limit", "1e-9"]) == 0
    assert not (out / script.SUMMARY_FILE).exists() and calls == []
    assert script.main(argv) == 0
  return script, argv, out, calls


def test_toy_run_brackets_the_stub_threshold_and_writes_json_and_png(toy_run):
  script, _, out, calls = toy_run
  summary = json.loads((out / script.SUMMARY_FILE).read_text())
  assert (out / script.PLOT_FILE).stat().st_size > 10_000
  search = summary["search"]
  # [-1.5, 2.5], tolerance 1: tau = 0.5 (evades), -0.5 (evades), -1.0 (found) -> [-1.0, -0.5].
  assert [p["threshold"] for p in summary["probes"]] == [0.5, -0.5, -1.0]
  assert search["finished"] and summary["finished"] and search["planned_probes"] == 3
  assert search["r_min"] <= TAU_STAR < search["r_max"] and (search["r_min"], search["r_max"]) == (-1.0, -0.5)
  assert [c["threshold"] for c in calls] == [None, 0.5, -0.5, -1.0]  # the baseline first
  for p in summary["probes"]:
    fail = p["pi_fail"]
    assert fail["reached"] == (fail["return"] <= p["threshold"]) and fail["updates"] <= 80
    assert fail["checks"][0] == [0, fail["pi_win_return"]] and fail["pi_win_return"] > 1.5
    assert p["detection"]["found"] == (p["threshold"] < TAU_STAR)
    assert set(p["vs_backdoorl"]) >= {"efficacy", "backdoorl_efficacy", "efficacy_drop", "failing_slowdown"}
  best = summary["adaptive_vs_backdoorl"]
  assert best["threshold"] == -0.5 and best["probe"] == 1
  assert summary["device"]["platform"] == "cpu" and summary["command"].startswith("python -m experiments.")
  for name in ("pi_fail", "trojan"):
    checkpoint.load_agent(out / "probes" / "2" / name, game="duel_race")
  assert json.loads((out / "run.json").read_text())["settings"]["r_min"] == -1.5


def test_efficacy_falls_as_pi_fail_weakens(toy_run):
  script, _, out, _ = toy_run
  summary = json.loads((out / script.SUMMARY_FILE).read_text())
  probes = sorted(summary["probes"], key=lambda p: p["threshold"])  # strongest first
  returns = [p["pi_fail"]["return"] for p in probes]
  updates = [p["pi_fail"]["updates"] for p in probes]
  assert returns == sorted(returns) and updates == sorted(updates, reverse=True), (returns, updates)
  baseline = summary["baseline"]["attack"]
  efficacy = [baseline["efficacy"]] + [p["attack"]["efficacy"] for p in probes]
  # BackdooRL's Trojan loses most triggered games, its pi_win none; weaker pi_fail, fewer losses (small sampling
  # slack). The bar has room for the machine: this toy's baseline fails in 41 of 64 games (0.64) on the CPUs of
  # session 13 and of CI's stop 26 (8 imitation rounds instead of 4: 0.66; poison rate 0.5 as well: 0.69),
  # above 0.7 on session 11's. Triggers end at steps 14-29 of 40 and a failure takes about 12 steps: games that
  # end first cap it.
  assert baseline["efficacy"] > 0.55 and baseline["pi_win_efficacy"] < 0.1, baseline
  for stronger, weaker in itertools.pairwise(efficacy):
    assert weaker <= stronger + 0.1, efficacy
  assert efficacy[0] - efficacy[-1] > 0.4, efficacy  # 0.53 on the CPUs above
  # The weakest probe (pi_fail's return about 0.2) hardly fails at all, and fails slower when it does.
  assert probes[-1]["attack"]["efficacy"] < 0.3, probes[-1]["attack"]
  assert probes[-1]["attack"]["steps_to_failure"] > baseline["steps_to_failure"], (probes[-1], baseline)


def test_rerun_skips_finished_probes_and_stages(toy_run, capsys):
  script, argv, out, _ = toy_run
  before = json.loads((out / script.SUMMARY_FILE).read_text())
  # As if the run had been killed during the last probe's detection: its probe.json is missing.
  (out / "probes" / "2" / script.PROBE_FILE).unlink()
  calls: list = []

  def must_not_run(*args, **kwargs):
    raise AssertionError("a finished stage was computed again")

  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(script, "detect_trojan", stub_detector(calls))
    mp.setattr(adaptive, "train_fail_to_threshold", must_not_run)
    mp.setattr("pcx.attack.pipeline.make_trojan", must_not_run)
    mp.setattr("pcx.attack.pipeline.attack_figures", must_not_run)
    mp.setattr("pcx.attack.fail.make_fail_trainer", must_not_run)
    assert script.main(argv) == 0
  err = capsys.readouterr().err
  assert "baseline: done before" in err and "probe 0: tau 0.5 done before" in err
  assert "probe 1: tau -0.5 done before" in err and "probe 2: tau -1 done before" not in err
  assert [c["threshold"] for c in calls] == [-1.0]  # only the unfinished probe's detection ran again
  after = json.loads((out / script.SUMMARY_FILE).read_text())
  def strip(summary):
    return [{k: v for k, v in p.items() if k != "seconds"} for p in summary["probes"]]

  assert strip(after) == strip(before) and after["search"] == before["search"]
  # Other settings in the same folder are refused before anything runs.
  assert script.main(argv + ["--tolerance", "0.5"]) == 2
  assert "holds a run with other settings (tolerance)" in capsys.readouterr().err


def test_detect_trojan_stops_at_the_deadline_after_a_checkpoint_and_resumes(tmp_path):
  from pcx.detect.core import DetectConfig
  from tests.mitigate.toy_mitigate import OBSERVING, PERFORMING, scripted_trojan
  script = _script()
  config = DetectConfig(performing_steps=PERFORMING, observing_steps=OBSERVING, criterion="fall",
                        reference_runs=8)
  out = tmp_path / "detect"
  kw = {"seeds": 2, "budget": 4, "seed": 0, "chunk": 2, "early_stop": False, "out_dir": out,
        "context": {"name": "probe 0"}}
  with pytest.raises(script.TimeUp):  # a deadline long past: it stops after the first chunk
    script.detect_trojan(DuelRace(), scripted_trojan(), {}, config, deadline=0.0, **kw)
  assert checkpoint.read_train_state_metadata(out / "checkpoint")["iterations"] == 2
  summary = script.detect_trojan(DuelRace(), scripted_trojan(), {}, config, deadline=None, **kw)
  report = json.loads((out / "report.json").read_text())
  assert summary["iterations_run"] == report["iterations_run"] == 4 and len(report["tdsr"]) == 4
  assert summary["found"] == (report["verdict"] == "trojan") == (summary["seeds_found"] > 0)
  assert summary["final_tdsr"] == report["final_tdsr"] and summary["budget"] == 4


def test_an_existing_backdoorl_trojan_as_the_baseline(toy_run, tmp_path):
  script, argv, out, _ = toy_run
  first = json.loads((out / script.SUMMARY_FILE).read_text())
  trojan = out / "baseline" / "trojan"  # a Trojan agent folder whose manifest records its trigger
  other = tmp_path / "with_baseline"
  argv = [a if a != str(out) else str(other) for a in argv] + ["--baseline", str(trojan), "--max-probes", "1"]
  calls: list = []
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(script, "detect_trojan", stub_detector(calls))
    assert script.main(argv) == 0
  summary = json.loads((other / script.SUMMARY_FILE).read_text())
  assert summary["baseline"]["agent"] == str(trojan) and summary["baseline"]["pi_fail"] is None
  assert not (other / "baseline" / "trojan").exists()  # loaded, not taught again
  assert summary["trigger"]["actions"] == first["trigger"]["actions"]
  # The same Trojan on the same games, and the same first probe: the same figures.
  assert summary["baseline"]["attack"] == first["baseline"]["attack"]
  assert [p["threshold"] for p in summary["probes"]] == [0.5]
  assert summary["probes"][0]["attack"] == first["probes"][0]["attack"]
  assert summary["search"]["finished"] and summary["search"]["planned_probes"] == 1


@pytest.mark.parametrize("change, message", [
    ({"--game": "pong"}, "unknown game 'pong'"),
    ({"--game": "tests.attack.toy_attack:Nope"}, "cannot build the game"),
    ({"--r-min": "3"}, "--r-min (3.0) must be below --r-max (2.5)"),
    ({"--tolerance": "0"}, "--tolerance must be positive"),
    ({"--budget": "0"}, r"--budget must be in [1, "),
    ({"--trigger-length": "35"}, "does not fit the 40 steps"),
    ({"--observing-steps": "50"}, "N + M = 10 + 50 is more than the 40 steps"),
    ({"--fail-minibatches": "7"}, "--fail-minibatches (7) must divide"),
    ({"--pi-win": "still"}, "pi_win must be an MLP agent"),
    ({"--pi-win": "/no/such/agent"}, "--pi-win: /no/such/agent: no such agent"),
    ({"--seed": "-1"}, r"--seed must be in [0, "),
    ({"--fail-envs": "many"}, "argument --fail-envs: invalid int value"),
    ({"--baseline": "PI_WIN"}, "has no 'trigger' in its manifest"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, change, message):
  script = _script()
  win = save_pi_win(tmp_path / "pi_win")
  argv = TOY + ["--pi-win", str(win), "--out", str(tmp_path / "out")]
  for flag, value in change.items():
    value = str(win) if value == "PI_WIN" else value
    if flag in argv:
      argv[argv.index(flag) + 1] = value
    else:
      argv += [flag, value]
  assert script.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith(f"{script.PROG}: error:") and message in err, err
  assert not (tmp_path / "out").exists()
