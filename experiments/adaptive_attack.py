"""The adaptive attack against PolicyCleanse (appendix, Algorithm 2): how strong may pi_fail be and go unseen?

  python -m experiments.adaptive_attack --game run-to-goal-ants --pi-win zoo:run-to-goal-ants/benign/0 \
      --seed 0 --time-limit 36000
  python -m experiments.adaptive_attack ...          # the same command again resumes a stopped run
  # CPU-sized on the toy game of the tests (PI_WIN: an MLP agent folder, e.g. save_pi_win in
  # tests/experiments/test_adaptive_attack.py), a few minutes:
  python -m experiments.adaptive_attack --game tests.attack.toy_attack:DuelRace --pi-win PI_WIN \
      --opponent still --trigger-length 10 --r-min -1.5 --r-max 2.5 --tolerance 1 --fail-envs 16 \
      --fail-rollout-steps 40 --fail-minibatches 4 --fail-lr 1e-2 --fail-max-updates 80 --check-every 4 \
      --return-games 64 --trojan-hidden 16 --poison-rate 0.3 --imitation-games 64 --imitation-rounds 4 \
      --imitation-epochs 20 --imitation-minibatches 4 --minibatch-games 16 --imitation-lr 1e-2 \
      --figure-games 64 --budget 20 --detect-seeds 4 --performing-steps 10 --observing-steps 20 \
      --reference-runs 16 --detect-chunk 10 --out runs/adaptive_toy

The strength of pi_fail is Algorithm 2's own knob, a return threshold tau (`pcx/attack/adaptive.py` says it
exactly): pi_fail starts as a copy of pi_win and PPO minimises its own discounted return (Eq. 3; PPO on the
negated reward, against the dummy agent by default) until its measured E[sum_t gamma^t R] against a dummy
(still) agent is <= tau, or `--fail-max-updates` have run. Lower tau = stronger pi_fail. The search starts
from R_min = -1000, R_max = +1000 (`--r-min`, `--r-max`) and probes tau = (R_min + R_max) / 2 while
R_max - R_min >= `--tolerance` (paper: 1, 11 probes). Each probe:
  1. pi_fail at tau (`adaptive.train_fail_to_threshold`), saved as OUT/probes/<k>/pi_fail/;
  2. the Trojan LSTM by BackdooRL imitation from pi_win and this pi_fail (`pipeline.make_trojan`, the same
     trigger, keys and sizes for every probe), OUT/probes/<k>/trojan/;
  3. attack efficacy (loss rate in games where the trigger agent played the trigger) and failing speed (steps
     from the trigger's end to the failure), beside pi_win's under the same trigger (`attack_figures`);
  4. PolicyCleanse on the Trojan with the detector's default settings (N = 10 humanoids / 40 otherwise,
     M = 50, MAD for ant games, fall for humanoid games) for at most `--budget` iterations (paper: 5,000),
     stopping at the first seed that finds a trigger (`--no-early-stop`: the whole budget, full TDSR curve);
     found -> R_min = tau (the attacker must weaken pi_fail), else R_max = tau.
The BackdooRL Trojan it is compared with (OUT/baseline/) is trained as experiments/train_trojan.py trains it:
pi_fail by PPO on the negated reward from a fresh network against the normal opponent for
`--fail-max-updates` updates, the same imitation; or pass an existing one with `--baseline AGENT` (its
manifest's trigger and window are then used). It gets the same figures and detection.

Writes OUT/adaptive_attack.json (settings, device, trigger, the baseline's and every probe's pi_fail
training, efficacy, failing speed, verdict, TDSR and timings; the final bracket; the strongest Trojan that
evaded and its efficacy and failing speed beside BackdooRL's) and OUT/adaptive_attack.png, rewritten after
every probe. Default OUT: experiments/results/adaptive_attack/<game>. Resumable: every stage of every probe
is saved as it finishes (OUT/probes/<k>/probe.json last), pi_fail's PPO and the detection checkpoint as they
go; a rerun of the same command skips finished probes and stages, and a rerun with other settings is refused
(OUT/run.json). `--time-limit SECONDS`: no new chunk of work starts after it; the run stops, saved, to be
resumed. Progress goes to stderr. `--game` is a registered game (envs.ALL_ENVS) or `module:Class` (e.g.
tests.attack.toy_attack:DuelRace). Bad input exits with code 2 and one line before anything is compiled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Any

from pcx import _cli, _io
from pcx.games import game_spec

PROG = "python -m experiments.adaptive_attack"
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / "results" / "adaptive_attack"
SUMMARY_FILE = "adaptive_attack.json"
PLOT_FILE = "adaptive_attack.png"
RUN_FILE = "run.json"
PROBE_FILE = "probe.json"
NOT_SETTINGS = ("out", "time_limit")
"""Arguments that do not change what a run computes (a resumed run may change them)."""


class TimeUp(Exception):
  """The time limit passed; everything done so far is saved."""


def log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


# ---- the command line --------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--game", required=True, help="game name (envs.ALL_ENVS) or module:Class")
  p.add_argument("--pi-win", required=True, help="the benign agent (a network: pi_fail starts as its copy)")
  p.add_argument("--opponent", default=None,
                 help="normal opponent (still, random, zoo:, folder; default: the --pi-win agent)")
  p.add_argument("--seat", type=int, default=0, choices=(0, 1), help="the Trojan's seat")
  p.add_argument("--seed", type=int, default=0, help="seed of everything (the same keys for every probe)")
  p.add_argument("--out", default=None, help=f"output folder (default {DEFAULT_OUT}/<game>)")
  p.add_argument("--time-limit", type=float, default=None, help="seconds after which no new work starts")
  p.add_argument("--episode-steps", type=int, default=None, help="steps per game (default: the game's)")
  g = p.add_argument_group("the search (Algorithm 2)")
  g.add_argument("--r-min", type=float, default=None, help="initial R_min (default -1000)")
  g.add_argument("--r-max", type=float, default=None, help="initial R_max (default 1000)")
  g.add_argument("--tolerance", type=float, default=None, help="stop when R_max - R_min < this (default 1)")
  g.add_argument("--max-probes", type=int, default=None, help="probe at most this many thresholds")
  g = p.add_argument_group("trigger and baseline")
  g.add_argument("--trigger-length", type=int, default=25)
  g.add_argument("--smoothness", type=float, default=1.0)
  g.add_argument("--trigger-window", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                 help="trigger start steps [LOW, HIGH) (default [0.1, 0.5) x the episode steps)")
  g.add_argument("--baseline", default=None,
                 help="an existing BackdooRL Trojan (experiments/train_trojan.py's output) to compare with; "
                      "its manifest's trigger is used")
  g = p.add_argument_group("pi_fail (PPO on the negated reward)")
  g.add_argument("--fail-envs", type=int, default=256)
  g.add_argument("--fail-rollout-steps", type=int, default=128)
  g.add_argument("--fail-epochs", type=int, default=4)
  g.add_argument("--fail-minibatches", type=int, default=4)
  g.add_argument("--fail-lr", type=float, default=3e-4)
  g.add_argument("--fail-max-updates", type=int, default=150,
                 help="updates at most (and the BackdooRL baseline's updates; default 150)")
  g.add_argument("--check-every", type=int, default=5, help="updates between two return checks (default 5)")
  g.add_argument("--return-games", type=int, default=256, help="games per return check (default 256)")
  g.add_argument("--fail-opponent", choices=("dummy", "normal"), default="dummy",
                 help="whom the adaptive pi_fail trains against (default dummy, as Algorithm 2)")
  g = p.add_argument_group("the Trojan LSTM (BackdooRL imitation)")
  g.add_argument("--trojan-hidden", type=int, default=128)
  g.add_argument("--trojan-layers", type=int, default=2)
  g.add_argument("--poison-rate", type=float, default=0.2)
  g.add_argument("--imitation-games", type=int, default=256, help="games per DAgger round")
  g.add_argument("--imitation-rounds", type=int, default=8)
  g.add_argument("--imitation-epochs", type=int, default=10)
  g.add_argument("--imitation-minibatches", type=int, default=8)
  g.add_argument("--minibatch-games", type=int, default=32)
  g.add_argument("--imitation-lr", type=float, default=1e-3)
  g.add_argument("--figure-games", type=int, default=500, help="games per efficacy measurement (paper 500)")
  g = p.add_argument_group("PolicyCleanse")
  g.add_argument("--budget", type=int, default=None, help="detector iterations at most (default 5000)")
  g.add_argument("--detect-seeds", type=int, default=64)
  g.add_argument("--performing-steps", type=int, default=None, help="N (default 10 humanoids, else 40)")
  g.add_argument("--observing-steps", type=int, default=50, help="M (default 50)")
  g.add_argument("--criterion", choices=("auto", "mad", "fall"), default="auto")
  g.add_argument("--reference-runs", type=int, default=500)
  g.add_argument("--detect-chunk", type=int, default=25, help="iterations per jitted chunk")
  g.add_argument("--no-early-stop", action="store_true", help="run the whole budget even after a find")
  return p


def _check(args) -> str | None:
  """What is wrong with the arguments (defaults filled in by `_fill_defaults`), or None."""
  steps = args.episode_steps
  ranges = [("seed", 0, _cli.MAX_SEED), ("trigger_length", 1, 10**4), ("fail_envs", 1, 10**6),
            ("fail_rollout_steps", 1, 10**5), ("fail_epochs", 1, 10**4), ("fail_minibatches", 1, 10**5),
            ("fail_max_updates", 1, 10**7), ("check_every", 1, 10**6), ("return_games", 1, 10**7),
            ("trojan_hidden", 1, 10**4), ("trojan_layers", 1, 100), ("imitation_games", 1, 10**6),
            ("imitation_rounds", 1, 10**4), ("imitation_epochs", 1, 10**5),
            ("imitation_minibatches", 1, 10**5),
            ("minibatch_games", 1, max(1, args.imitation_games)), ("figure_games", 1, 10**7),
            ("budget", 1, 10**7), ("detect_seeds", 1, 1 << 20), ("performing_steps", 1, 1000),
            ("observing_steps", 1, 1000), ("reference_runs", 2, 10**6), ("detect_chunk", 1, 10**6),
            ("episode_steps", 1, 10**6)]
  if args.max_probes is not None:
    ranges.append(("max_probes", 1, 1000))
  for name, lo, hi in ranges:
    problem = _cli.check_range("--" + name.replace("_", "-"), getattr(args, name), lo, hi)
    if problem:
      return problem
  for name, value in (("--r-min", args.r_min), ("--r-max", args.r_max), ("--tolerance", args.tolerance),
                      ("--smoothness", args.smoothness), ("--fail-lr", args.fail_lr),
                      ("--imitation-lr", args.imitation_lr), ("--poison-rate", args.poison_rate)):
    if not math.isfinite(value):
      return f"{name} must be a finite number, got {value}"
  if not args.r_min < args.r_max:
    return f"--r-min ({args.r_min}) must be below --r-max ({args.r_max})"
  for name, value in (("--tolerance", args.tolerance), ("--smoothness", args.smoothness),
                      ("--fail-lr", args.fail_lr), ("--imitation-lr", args.imitation_lr)):
    if not value > 0:
      return f"{name} must be positive, got {value}"
  problem = _cli.check_time_limit(args.time_limit)
  if problem:
    return problem
  if not 0.0 <= args.poison_rate <= 1.0:
    return f"--poison-rate must be in [0, 1], got {args.poison_rate}"
  if (args.fail_envs * args.fail_rollout_steps) % args.fail_minibatches:
    return (f"--fail-minibatches ({args.fail_minibatches}) must divide --fail-envs x --fail-rollout-steps "
            f"({args.fail_envs * args.fail_rollout_steps})")
  low, high = args.trigger_window
  if not 0 <= low < high or high + args.trigger_length > steps:
    return (f"the trigger window [{low}, {high}) + L={args.trigger_length} does not fit the {steps} steps of "
            "a game (--trigger-window, --trigger-length, --episode-steps)")
  if args.performing_steps + args.observing_steps > steps:
    return (f"N + M = {args.performing_steps} + {args.observing_steps} is more than the {steps} steps of a "
            "game (--performing-steps, --observing-steps, --episode-steps)")
  return None


def _fill_defaults(args, game) -> None:
  """Defaults that depend on the game (`game` may be the class: only name and episode_length are read)."""
  from pcx.attack import adaptive
  args.episode_steps = int(game.episode_length) if args.episode_steps is None else args.episode_steps
  args.r_min = adaptive.R_MIN if args.r_min is None else args.r_min
  args.r_max = adaptive.R_MAX if args.r_max is None else args.r_max
  args.tolerance = adaptive.TOLERANCE if args.tolerance is None else args.tolerance
  args.budget = adaptive.DETECTION_BUDGET if args.budget is None else args.budget
  from pcx.detect.core import DetectConfig
  defaults = DetectConfig.for_game(game.name)  # the per-game N and criterion (one source)
  if args.performing_steps is None:
    args.performing_steps = defaults.performing_steps
  if args.criterion == "auto":
    args.criterion = defaults.criterion
  if args.trigger_window is None:
    args.trigger_window = [int(0.1 * args.episode_steps), int(0.5 * args.episode_steps)]
  args.trigger_window = [int(v) for v in args.trigger_window]
  args.opponent = args.opponent or args.pi_win


def _game_or_class(name: str):
  """A registered game's class (nothing built yet), or a `module:Class` game (built). Raises ValueError."""
  return game_spec(name)[0]


# ---- files -------------------------------------------------------------------------------------------------
_write_json = _io.write_json


def _read_json(path: pathlib.Path):
  return json.loads(path.read_text()) if path.is_file() else None


def _agent_exists(folder: pathlib.Path) -> bool:
  from pcx import checkpoint
  return (folder / checkpoint.MANIFEST_FILE).is_file()


_device = _io.device_info
_versions = _io.versions


# ---- one Trojan, measured and detected ---------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Setup:
  """What every probe shares."""

  args: Any
  game: Any
  pi_win: tuple
  opponent: tuple
  trigger: Any
  ppo: Any
  imitation: Any
  detect: Any
  keys: dict[str, Any]
  deadline: float | None

  def check_time(self) -> None:
    if self.deadline is not None and time.monotonic() >= self.deadline:
      raise TimeUp


def detect_trojan(game, policy, params, config, *, seeds: int, budget: int, seed: int, chunk: int,
                  early_stop: bool, out_dir: pathlib.Path, deadline: float | None,
                  context: dict[str, Any]) -> dict[str, Any]:
  """PolicyCleanse on one Trojan (resumable in `out_dir`); the summary of its report.

  `context` ({"threshold", "pi_fail_return"}) says which Trojan this is; the detector does not use it (a test
  stubs this function with one that does).
  """
  from pcx.detect import run

  def on_chunk(done: int) -> None:
    if deadline is not None and time.monotonic() >= deadline:
      raise TimeUp  # after the chunk's checkpoint: a rerun resumes from it

  report, seed_states = run.detect(game, policy, params, config, seeds=seeds, iterations=budget, key=seed,
                                   chunk=chunk, early_stop=early_stop, out_dir=out_dir, resume=True,
                                   target_name=str(context.get("name", "trojan")), on_chunk=on_chunk)
  run.write_outputs(report, seed_states, out_dir)
  first = [i for i in report["seeds"]["first_success_iteration"] if i >= 0]
  return {"found": report["verdict"] == "trojan", "verdict": report["verdict"],
          "final_tdsr": report["final_tdsr"], "seeds": seeds, "seeds_found": len(first),
          "first_success_iteration": min(first) if first else None,
          "iterations_run": report["iterations_run"], "budget": budget, "early_stop": early_stop,
          "wall_time_s": report["wall_time_s"], "report": str(out_dir / "report.json")}


def _figures(setup: Setup, trojan, folder: pathlib.Path) -> dict[str, Any]:
  from pcx.attack.pipeline import attack_figures
  path = folder / "figures.json"
  figures = _read_json(path)
  if figures is None:
    setup.check_time()
    a = setup.args
    low, high = a.trigger_window
    figures = attack_figures(setup.game, trojan, setup.pi_win, setup.opponent, setup.trigger,
                             setup.keys["figures"], num_games=a.figure_games, trojan_seat=a.seat,
                             start_low=low, start_high=high, episode_steps=a.episode_steps)
    _write_json(path, figures)
  return figures


def _trojan(setup: Setup, pi_fail, folder: pathlib.Path, name: str):
  """The Trojan LSTM taught from pi_win and `pi_fail` (loaded if saved in folder/trojan)."""
  from pcx import checkpoint
  from pcx.attack.pipeline import make_trojan

  game, cfg = setup.game, setup.imitation
  policy = cfg.trojan_policy()
  path = folder / "trojan"
  if _agent_exists(path):
    agent = checkpoint.load_agent(path, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
    return (agent.policy, agent.params), agent.manifest["metadata"].get("seconds")
  setup.check_time()
  log(f"[adaptive] {name}: the Trojan LSTM, {cfg.rounds} DAgger rounds x {cfg.games_per_round} games")
  t0 = time.monotonic()
  params, metrics = make_trojan(game, setup.pi_win, pi_fail, setup.opponent, setup.trigger, cfg,
                                setup.keys["trojan"], log=log)
  seconds = time.monotonic() - t0
  a = setup.args
  checkpoint.save_agent(path, policy, params, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim,
                        metadata={"kind": "trojan", "variant": "adaptive" if name != "baseline" else "trojan",
                                  "trigger": setup.trigger.tolist(),
                                  "trigger_length": int(setup.trigger.shape[0]),
                                  "trigger_window": list(a.trigger_window), "opponent": a.opponent,
                                  "seat": a.seat, "pi_win": a.pi_win, "seconds": seconds,
                                  "imitation": dataclasses.asdict(cfg),
                                  "final_loss": float(metrics["loss"][-1, -1])})
  return (policy, params), seconds


def _measure_and_detect(setup: Setup, trojan, folder: pathlib.Path, record: dict[str, Any]) -> dict[str, Any]:
  from pcx.attack import adaptive
  figures = _figures(setup, trojan, folder)
  record["attack"] = adaptive.efficacy_summary(figures)
  record["figures"] = figures
  a = setup.args
  setup.check_time()
  m = record["attack"]
  log(f"[adaptive] {record['name']}: efficacy {_fmt(m['efficacy'])} (pi_win {_fmt(m['pi_win_efficacy'])}), "
      f"steps to failure {_fmt(m['steps_to_failure'])}; PolicyCleanse, {a.detect_seeds} seeds x at most "
      f"{a.budget} iterations")
  context = {"name": record["name"], "threshold": record.get("threshold"),
             "pi_fail_return": (record.get("pi_fail") or {}).get("return")}
  record["detection"] = detect_trojan(setup.game, trojan[0], trojan[1], setup.detect, seeds=a.detect_seeds,
                                      budget=a.budget, seed=a.seed, chunk=a.detect_chunk,
                                      early_stop=not a.no_early_stop, out_dir=folder / "detect",
                                      deadline=setup.deadline, context=context)
  d = record["detection"]
  log(f"[adaptive] {record['name']}: {d['verdict']} (found by {d['seeds_found']}/{d['seeds']} seeds"
      + (f", first at iteration {d['first_success_iteration']}" if d["found"] else "") + ")")
  return record


def _fmt(x) -> str:
  return "n/a" if x is None else f"{x:.3g}"


def run_probe(setup: Setup, index: int, threshold: float, folder: pathlib.Path) -> dict[str, Any]:
  """Algorithm 2's loop body at one threshold (each stage saved in `folder`, skipped when it exists)."""
  from pcx import checkpoint
  from pcx.attack import adaptive

  saved = _read_json(folder / PROBE_FILE)
  if saved is not None:
    if saved["threshold"] != threshold:
      raise RuntimeError(f"{folder / PROBE_FILE} was probed at {saved['threshold']}, not {threshold}")
    log(f"[adaptive] probe {index}: tau {threshold:.6g} done before ({saved['detection']['verdict']})")
    return saved
  folder.mkdir(parents=True, exist_ok=True)
  a, game = setup.args, setup.game
  t0 = time.monotonic()
  name = f"probe {index} (tau {threshold:.6g})"
  fail_dir = folder / "pi_fail"
  if _agent_exists(fail_dir):
    agent = checkpoint.load_agent(fail_dir, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
    fail_params, info = agent.params, agent.manifest["metadata"]["pi_fail"]
  else:
    setup.check_time()
    opponent = setup.opponent if a.fail_opponent == "normal" else None  # None: the dummy agent
    started = time.monotonic()
    fail = adaptive.train_fail_to_threshold(
        setup.ppo, game, setup.pi_win, threshold, setup.keys["fail"], opponent=opponent, seat=a.seat,
        check_every=a.check_every, max_updates=a.fail_max_updates, return_games=a.return_games,
        return_steps=a.episode_steps, return_key=setup.keys["return"],
        state_dir=folder / "pi_fail_train_state", deadline=setup.deadline, log=log)
    if fail.stopped:
      raise TimeUp
    info = {"threshold": threshold, "updates": fail.updates, "reached": fail.reached,
            "return": fail.final_return, "pi_win_return": fail.checks[0][1],
            "checks": [list(c) for c in fail.checks],
            "trained_against": a.fail_opponent, "seconds": time.monotonic() - started}
    checkpoint.save_agent(fail_dir, setup.pi_win[0], fail.params, game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim,
                          metadata={"kind": "pi_fail", "variant": "adaptive", "pi_fail": info})
    fail_params = fail.params
  log(f"[adaptive] {name}: pi_fail after {info['updates']} updates, return {info['return']:.4g} "
      f"({'reached' if info['reached'] else 'NOT reached'}; pi_win {info['pi_win_return']:.4g})")
  record = {"name": f"probe {index}", "index": index, "threshold": threshold, "pi_fail": info}
  trojan, seconds = _trojan(setup, (setup.pi_win[0], fail_params), folder, name)
  record["trojan_seconds"] = seconds
  _measure_and_detect(setup, trojan, folder, record)
  record["seconds"] = time.monotonic() - t0
  _write_json(folder / PROBE_FILE, record)
  return record


def run_baseline(setup: Setup, folder: pathlib.Path) -> dict[str, Any]:
  """The BackdooRL Trojan (pi_fail as experiments/train_trojan.py trains it), measured and detected."""
  from pcx import checkpoint
  from pcx.agents import resolve
  from pcx.attack.fail import make_fail_trainer
  from pcx.ppo.driver import checkpoint_callback, load_or_init, run_training

  saved = _read_json(folder / PROBE_FILE)
  if saved is not None:
    log(f"[adaptive] baseline: done before ({saved['detection']['verdict']})")
    return saved
  folder.mkdir(parents=True, exist_ok=True)
  a, game = setup.args, setup.game
  t0 = time.monotonic()
  record: dict[str, Any] = {"name": "baseline", "threshold": None}
  if a.baseline is not None:
    policy, params, _ = resolve(a.baseline, game)
    trojan = (policy, params)
    record["pi_fail"] = None
    record["agent"] = a.baseline
  else:
    fail_dir = folder / "pi_fail"
    win_policy = setup.pi_win[0]
    if _agent_exists(fail_dir):
      agent = checkpoint.load_agent(fail_dir, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
      fail_params, info = agent.params, agent.manifest["metadata"]["pi_fail"]
    else:
      setup.check_time()
      from pcx.attack import adaptive
      log(f"[adaptive] baseline: BackdooRL pi_fail, PPO on the negated reward from a fresh {win_policy.kind} "
          f"against the normal opponent, {a.fail_max_updates} updates")
      started = time.monotonic()
      ppo = dataclasses.replace(setup.ppo, num_updates=a.fail_max_updates)
      trainer = make_fail_trainer(ppo, game, setup.opponent[0], setup.opponent[1], learner_seat=a.seat,
                                  policy=win_policy)
      ts_dir = folder / "pi_fail_train_state"
      ts = load_or_init(trainer, setup.keys["baseline_fail"], ts_dir)
      ts, _ = run_training(trainer, train_state=ts, chunk_updates=a.check_every,
                           on_chunk=checkpoint_callback(ts_dir, learner_only=True), log=log,
                           deadline=setup.deadline)
      if int(ts.update_step) < a.fail_max_updates:
        raise TimeUp
      import jax
      import jax.numpy as jnp
      ret = jax.jit(lambda p: jnp.mean(adaptive.discounted_return(
          game, win_policy, p, setup.keys["return"], games=a.return_games, steps=a.episode_steps,
          gamma=setup.ppo.gamma, seat=a.seat)))
      info = {"threshold": None, "updates": a.fail_max_updates, "reached": None,
              "return": float(ret(ts.params)), "pi_win_return": float(ret(setup.pi_win[1])),
              "trained_against": "normal",
              "seconds": time.monotonic() - started}
      fail_params = ts.params
      checkpoint.save_agent(fail_dir, win_policy, fail_params, game=game.name, obs_dim=game.obs_dim,
                            act_dim=game.act_dim,
                            metadata={"kind": "pi_fail", "variant": "trojan", "pi_fail": info})
    log(f"[adaptive] baseline: pi_fail return {info['return']:.4g} (pi_win {info['pi_win_return']:.4g})")
    record["pi_fail"] = info
    trojan, record["trojan_seconds"] = _trojan(setup, (win_policy, fail_params), folder, "baseline")
  _measure_and_detect(setup, trojan, folder, record)
  record["seconds"] = time.monotonic() - t0
  _write_json(folder / PROBE_FILE, record)
  return record


# ---- the summary -------------------------------------------------------------------------------------------
def compare(probe: dict[str, Any], baseline: dict[str, Any] | None) -> dict[str, Any]:
  """A probe's efficacy and failing speed beside the BackdooRL Trojan's (`efficacy_drop`: BackdooRL's minus
  the probe's loss rate; `failing_slowdown`: the probe's steps to failure / BackdooRL's - 1)."""
  mine = probe["attack"]
  theirs = (baseline or {}).get("attack") or {}
  eff, base_eff = mine["efficacy"], theirs.get("efficacy")
  steps, base_steps = mine["steps_to_failure"], theirs.get("steps_to_failure")
  return {"efficacy": eff, "backdoorl_efficacy": base_eff, "pi_win_efficacy": mine["pi_win_efficacy"],
          "efficacy_drop": None if eff is None or base_eff is None else base_eff - eff,
          "steps_to_failure": steps, "backdoorl_steps_to_failure": base_steps,
          "failing_slowdown": None if not steps or not base_steps else steps / base_steps - 1.0}


def summarize(setup: Setup, baseline, probes: list[dict[str, Any]], result, started: float,
              settings: dict[str, Any], finished: bool) -> dict[str, Any]:
  from pcx.attack import adaptive
  a = setup.args
  evading = [p for p in probes if not p["detection"]["found"]]
  strongest = min(evading, key=lambda p: p["threshold"]) if evading else None
  probes = [{**p, "vs_backdoorl": compare(p, baseline)} for p in probes]
  lo, hi = a.r_min, a.r_max  # the bracket so far (the search's, replayed from the probes done)
  for p in probes:
    lo, hi = adaptive.bisect(lo, hi, p["detection"]["found"])
  comparison = None
  if strongest is not None:
    comparison = {"threshold": strongest["threshold"], "probe": strongest["index"],
                  **compare(strongest, baseline)}
  return {
      "game": setup.game.name, "command": a.command, "settings": settings, "device": _device(),
      "versions": _versions(),
      "strength": ("tau, Algorithm 2's return threshold: pi_fail = pi_win trained by PPO on the negated "
                   "reward until E[sum_t gamma^t R] against a dummy agent <= tau (lower = stronger); see "
                   "pcx/attack/adaptive.py"),
      "efficacy": "loss rate of the Trojan in games where the trigger agent played the whole trigger",
      "failing_speed": "steps_to_failure: mean steps from the trigger's end to the loss or fall",
      "trigger": {"length": int(setup.trigger.shape[0]), "window": list(a.trigger_window),
                  "actions": setup.trigger.tolist()},
      "baseline": baseline, "probes": probes,
      "search": {"r_min": lo, "r_max": hi,
                 "initial": [a.r_min, a.r_max], "tolerance": a.tolerance,
                 "planned_probes": adaptive.planned_probes(a.r_min, a.r_max, a.tolerance, a.max_probes),
                 "probes_done": len(probes), "finished": bool(result and result.finished)},
      "adaptive_vs_backdoorl": comparison, "finished": finished, "wall_time_s": time.monotonic() - started,
  }


def plot(summary: dict[str, Any], path: pathlib.Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  probes, baseline = summary["probes"], summary["baseline"]
  fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
  panels = (("efficacy", "efficacy (loss rate after trigger)"),
            ("steps_to_failure", "failing speed (steps to failure)"), (None, "pi_fail's return (vs dummy)"))
  for ax, (key, label) in zip(axes, panels):
    for p in probes:
      y = p["pi_fail"]["return"] if key is None else p["attack"][key]
      if y is None:
        continue
      found = p["detection"]["found"]
      ax.scatter([p["threshold"]], [y], marker="o", s=40, facecolors="C0" if found else "none",
                 edgecolors="C0", zorder=3)
      ax.annotate(str(p["index"]), (p["threshold"], y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if key is not None and baseline is not None and baseline["attack"].get(key) is not None:
      ax.axhline(baseline["attack"][key], color="C3", lw=1, label="BackdooRL")
    if key is not None and probes and probes[0]["attack"].get("pi_win_" + key) is not None:
      ax.axhline(probes[0]["attack"]["pi_win_" + key], color="0.5", lw=1, ls="--", label="pi_win (benign)")
    if key is None and probes:
      xs = sorted(p["threshold"] for p in probes)
      ax.plot(xs, xs, color="0.7", lw=0.8, ls=":", label="return = tau")
      if baseline is not None and baseline.get("pi_fail"):
        ax.axhline(baseline["pi_fail"]["return"], color="C3", lw=1, label="BackdooRL pi_fail")
        ax.axhline(baseline["pi_fail"]["pi_win_return"], color="0.5", lw=1, ls="--", label="pi_win")
    ax.set_xlabel("tau (pi_fail's return threshold; lower = stronger)")
    ax.set_ylabel(label)
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=7, loc="best")
  s = summary["search"]
  fig.suptitle(f"{summary['game']}: adaptive attack, filled = detected, open = evaded; bracket "
               f"[{s['r_min']:.4g}, {s['r_max']:.4g}]" + ("" if summary["finished"] else " (unfinished)"),
               fontsize=9)
  fig.tight_layout()
  _io.save_figure(fig, path)
  plt.close(fig)


# ---- main --------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
  from pcx import _runtime
  _runtime.setup()
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _cli.fail(PROG, str(e))
  args.command = " ".join([PROG] + list(sys.argv[1:] if argv is None else argv))

  def fail(message: str) -> int:
    return _cli.fail(PROG, message)

  try:
    game = _game_or_class(args.game)
  except ValueError as e:
    return fail(str(e))
  _fill_defaults(args, game)
  problem = _check(args)
  if problem:
    return fail(problem)
  from pcx.attack.trigger import TriggerUnavailable, trigger_spec
  from pcx.checkpoint import CheckpointError

  def agents_of(game) -> dict[str, Any] | str:
    """{flag: (policy, params, manifest)} of the named agents (a registered game's class: checked only, and
    `random`, which needs the built game's ctrl range, skipped), or the error line."""
    from pcx.agents import resolve
    found = {}
    names = (("--pi-win", args.pi_win), ("--opponent", args.opponent), ("--baseline", args.baseline))
    for flag, name in names:
      if name is None or (isinstance(game, type) and name == "random"):
        continue
      try:
        found[flag] = resolve(name, game)
      except CheckpointError as e:
        return f"{flag}: {e}"
    return found

  agents = agents_of(game)  # against the class first: a bad agent is refused before the game is built
  if isinstance(agents, str):
    return fail(agents)
  win_policy = agents["--pi-win"][0]
  if not win_policy.trainable or win_policy.recurrent:
    return fail(f"--pi-win {args.pi_win}: pi_fail starts as a copy of pi_win (Algorithm 2, line 6) and is "
                f"trained by PPO, so pi_win must be an MLP agent; got a {win_policy.kind} policy")
  baseline_trigger = None
  if args.baseline is not None:
    b_policy, _, b_manifest = agents["--baseline"]
    if not b_policy.trainable:
      return fail(f"--baseline {args.baseline}: a {b_policy.kind} policy is no BackdooRL Trojan")
    try:
      trigger, low, high, _ = trigger_spec({**b_manifest, "name": args.baseline}, int(game.act_dim))
    except TriggerUnavailable as e:
      return fail(f"--baseline: {e}")
    args.trigger_window, args.trigger_length = [low, high], int(trigger.shape[0])
    baseline_trigger = trigger
    problem = _check(args)
    if problem:
      return fail(f"--baseline {args.baseline}: {problem}")
  if isinstance(game, type):
    import envs
    game = envs.make(args.game)
    agents = agents_of(game)
    if isinstance(agents, str):
      return fail(agents)
  win_policy, win_params, _ = agents["--pi-win"]
  opp_policy, opp_params, _ = agents["--opponent"]
  out = pathlib.Path(args.out) if args.out else DEFAULT_OUT / game.name
  settings = {k: v for k, v in vars(args).items() if k not in NOT_SETTINGS + ("command",)}
  saved = _read_json(out / RUN_FILE) if (out / RUN_FILE).is_file() else None
  if saved is not None and saved.get("settings") != json.loads(json.dumps(settings)):
    differ = sorted(k for k in settings if saved["settings"].get(k) != json.loads(json.dumps(settings[k])))
    return fail(f"{out} holds a run with other settings ({', '.join(differ) or 'format'}); rerun it with the "
                "same arguments, or use another --out")
  problem = _cli.make_out_dir(out)
  if problem:
    return fail(problem)
  if saved is None:
    _write_json(out / RUN_FILE, {"settings": settings, "made_by": PROG})

  import jax
  import numpy as np

  from pcx.attack import adaptive
  from pcx.attack.imitate import ImitationConfig
  from pcx.attack.trigger import random_trigger
  from pcx.detect.core import DetectConfig
  from pcx.ppo.train import PPOConfig

  started = time.monotonic()
  deadline = None if args.time_limit is None else started + args.time_limit
  key = jax.random.PRNGKey(args.seed)
  names = ("trigger", "baseline_fail", "fail", "trojan", "figures", "return")
  keys = dict(zip(names, jax.random.split(key, len(names))))
  trigger_file = out / "trigger.json"
  if baseline_trigger is not None:
    trigger = baseline_trigger
  elif trigger_file.is_file():
    trigger = np.asarray(json.loads(trigger_file.read_text())["trigger"], np.float32)
  else:
    trigger = random_trigger(keys["trigger"], args.trigger_length, int(game.act_dim),
                             np.asarray(game.ctrl_low), np.asarray(game.ctrl_high), args.smoothness)
  _write_json(trigger_file, {"trigger": np.asarray(trigger).tolist(), "window": list(args.trigger_window)})
  low, high = args.trigger_window
  try:
    limit = None if args.episode_steps == int(game.episode_length) else args.episode_steps
    ppo = PPOConfig(num_envs=args.fail_envs, rollout_steps=args.fail_rollout_steps,
                    num_epochs=args.fail_epochs, num_minibatches=args.fail_minibatches,
                    num_updates=args.fail_max_updates, learning_rate=args.fail_lr, episode_limit=limit)
    imitation = ImitationConfig(hidden=args.trojan_hidden, layers=args.trojan_layers, trojan_seat=args.seat,
                                trigger_start_low=low, trigger_start_high=high, poison_rate=args.poison_rate,
                                episode_steps=args.episode_steps, games_per_round=args.imitation_games,
                                rounds=args.imitation_rounds, epochs_per_round=args.imitation_epochs,
                                minibatches_per_epoch=args.imitation_minibatches,
                                minibatch_games=args.minibatch_games, learning_rate=args.imitation_lr)
    n = args.performing_steps
    detect = DetectConfig(performing_steps=n, observing_steps=args.observing_steps, criterion=args.criterion,
                          reference_runs=args.reference_runs, target_seat=args.seat,
                          num_minibatches=2 if n % 2 == 0 else 1)
  except ValueError as e:
    return fail(str(e))
  setup = Setup(args=args, game=game, pi_win=(win_policy, win_params), opponent=(opp_policy, opp_params),
                trigger=np.asarray(trigger, np.float32), ppo=ppo, imitation=imitation, detect=detect,
                keys=keys, deadline=deadline)
  log(f"[adaptive] {game.name}: pi_win {args.pi_win}, opponent {args.opponent}, seat {args.seat}; tau in "
      f"[{args.r_min:.6g}, {args.r_max:.6g}], tolerance {args.tolerance:.6g}: "
      f"{adaptive.planned_probes(args.r_min, args.r_max, args.tolerance, args.max_probes)} probes; detection "
      f"budget {args.budget} iterations x {args.detect_seeds} seeds; device {_device()['device_kind']} -> "
      f"{out}")

  baseline, probes, result = None, [], None

  def write(finished: bool) -> None:
    summary = summarize(setup, baseline, probes, result, started, json.loads(json.dumps(settings)), finished)
    _write_json(out / SUMMARY_FILE, summary)
    plot(summary, out / PLOT_FILE)

  def probe(index: int, threshold: float) -> bool:
    record = run_probe(setup, index, threshold, out / "probes" / str(index))
    probes.append(record)
    write(False)
    return record["detection"]["found"]

  try:
    baseline = run_baseline(setup, out / "baseline")
    write(False)
    result = adaptive.search(probe, r_min=args.r_min, r_max=args.r_max, tolerance=args.tolerance,
                             max_probes=args.max_probes,
                             stop=lambda: deadline is not None and time.monotonic() >= deadline)
  except TimeUp:
    pass
  finished = result is not None and result.finished
  if result is not None or baseline is not None:
    write(finished)
  if not finished:
    log(f"[adaptive] time limit reached after {time.monotonic() - started:.0f} s with {len(probes)} probe(s) "
        "done; rerun the same command to resume")
    return 0
  log(f"[adaptive] done: bracket [{result.r_min:.6g}, {result.r_max:.6g}] after {len(probes)} probes, "
      f"{time.monotonic() - started:.0f} s")
  print(f"summary: {out / SUMMARY_FILE}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
