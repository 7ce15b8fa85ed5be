"""Detection over a set of agents with one set of settings, resumable: what the zoo experiments share.

experiments/detection.py (paper Fig. 4) and experiments/ablations.py (Fig. 6) screen many agents with the same
K seeds, I iterations and `DetectConfig` (`Settings`), from the same command-line options
(`add_run_arguments`, `check_run_arguments`, `prepare`):
- `run_experiment` screens the agents without a finished report with `pcx.detect.run.screen`, one jitted
  program per architecture (and seat) chunk (`plan_programs`), checkpointed after every chunk of iterations
  under OUT/groups/<id>/ and stopped by a deadline between chunks; each agent's report goes to
  OUT/agents/<agent>/report.json (`report_path`), with an `experiment` entry saying which settings made it
  (`finished`, `check_existing`: a folder holding another run's reports is refused);
- `record` / `load_records` read a report back as one row; `tdsr_by_kind` and `accuracy` summarise rows by
  the agents' kind (`pcx.detect.agents.KINDS`); `plot_band` draws one kind's TDSR band.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import pathlib
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pcx import _cli
from pcx.detect.agents import KINDS, UNKNOWN, Agent, AgentProblem, load_agents, make_config, truth
from pcx.games import game_spec

AGENTS_DIR = "agents"
GROUPS_DIR = "groups"
REPORT_FILE = "report.json"
KIND_COLORS = {"trojan": "tab:red", "dummy": "tab:orange", "random": "tab:purple", "benign": "tab:green",
               UNKNOWN: "tab:gray"}


def log(line: str) -> None:
  """A progress line on stderr."""
  print(line, file=sys.stderr, flush=True)


# ---- per-agent records and their summaries -----------------------------------------------------------------
def record(report: dict[str, Any], path: str | None = None) -> dict[str, Any]:
  """One agent's row from its report (written by `run_experiment`, with its `experiment` entry)."""
  exp = report.get("experiment", {})
  seeds = report["seeds"]
  found = [int(i) for i in seeds["first_success_iteration"] if i >= 0]
  kind = exp.get("kind", UNKNOWN)
  expected = truth(kind)
  max_index = [float(v) for v in seeds.get("max_anomaly_index", [])]
  return {
      "agent": exp.get("agent", report.get("target")), "kind": kind,
      "architecture": exp.get("architecture", "?"), "trigger_length": exp.get("trigger_length"),
      "verdict": report["verdict"],
      "correct": None if expected is None else report["verdict"] == expected,
      "seeds": int(seeds["count"]), "seeds_found": len(found), "final_tdsr": float(report["final_tdsr"]),
      "first_success": min(found) if found else None,
      "max_anomaly_index": max(max_index) if max_index else None,
      "iterations_run": int(report["iterations_run"]), "report": path,
      "tdsr": [float(v) for v in report["tdsr"]],
      "first_success_iteration": [int(i) for i in seeds["first_success_iteration"]],
  }


def tdsr_by_kind(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
  """{kind: median, q25, q75, min, max TDSR per iteration over its agents}; early-stopped curves are carried
  at their last value (TDSR never falls)."""
  out = {}
  for kind in KINDS + (UNKNOWN,):
    curves = [r["tdsr"] for r in records if r["kind"] == kind and r["tdsr"]]
    if not curves:
      continue
    length = max(len(c) for c in curves)
    arr = np.array([np.pad(np.asarray(c, float), (0, length - len(c)), mode="edge") for c in curves])
    out[kind] = {"agents": len(curves), "median": np.median(arr, 0).tolist(),
                 "q25": np.percentile(arr, 25, 0).tolist(), "q75": np.percentile(arr, 75, 0).tolist(),
                 "min": arr.min(0).tolist(), "max": arr.max(0).tolist()}
  return out


def accuracy(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
  """Verdict accuracy over the agents of known kind, overall and per kind (`flagged`: verdict trojan)."""
  known = [r for r in records if r["correct"] is not None]
  by_kind = {}
  for kind in KINDS + (UNKNOWN,):
    rows = [r for r in records if r["kind"] == kind]
    if rows:
      flagged = sum(r["verdict"] == "trojan" for r in rows)
      by_kind[kind] = {"agents": len(rows), "flagged": flagged,
                       "accuracy": None if kind == UNKNOWN else
                       sum(bool(r["correct"]) for r in rows) / len(rows)}
  correct = sum(bool(r["correct"]) for r in known)
  return {"overall": correct / len(known) if known else None, "correct": correct, "labelled": len(known),
          "by_kind": by_kind}


# ---- plots and tables --------------------------------------------------------------------------------------
def pyplot():
  """matplotlib.pyplot on the file-only Agg backend."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def plot_band(ax, curve: dict[str, Any], label: str, color: str) -> None:
  """Median line, interquartile band and min-max band of one `tdsr_by_kind` entry, in percent."""
  x = np.arange(1, len(curve["median"]) + 1)

  def pct(key):
    return np.asarray(curve[key]) * 100

  ax.plot(x, pct("median"), color=color, label=f"{label} ({curve['agents']})")
  ax.fill_between(x, pct("q25"), pct("q75"), color=color, alpha=0.25, lw=0)
  ax.fill_between(x, pct("min"), pct("max"), color=color, alpha=0.08, lw=0)


def fmt(value, spec: str = "") -> str:
  """`value` formatted by `spec`; None as '-' (tables)."""
  return "-" if value is None else format(value, spec)


# ---- settings, games, the shared command line --------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Settings:
  """What one detection run of every agent uses (`identity`: what a finished report must share)."""

  config: Any
  """The DetectConfig; its `target_seat` is replaced per agent when `seat` is None."""
  seeds: int
  iterations: int
  seed: int = 0
  early_stop: bool = False
  chunk: int = 25
  max_agents: int = 16
  devices: int | None = None
  seat: int | None = None
  """The target's seat for every agent; None: each agent's manifest `seat` (you-shall-not-pass), else 0."""

  def config_for(self, agent: Agent | None):
    if self.seat is not None or agent is None:
      return self.config
    seat = agent.metadata.get("seat")
    return dataclasses.replace(self.config, target_seat=seat if seat in (0, 1) else 0)

  def identity(self, game_name: str, agent: Agent | None = None) -> dict[str, Any]:
    """JSON-able: game, K, I, seed, early stop and the config (for `agent`: with its seat)."""
    return json.loads(json.dumps({"game": game_name, "seeds": self.seeds, "iterations": self.iterations,
                                  "seed": self.seed, "early_stop": self.early_stop,
                                  "config": dataclasses.asdict(self.config_for(agent))}))


def game_class_or_instance(spec: str):
  """(a Game class or instance with name/obs_dim/act_dim, build()): `pcx.games.game_spec` of a game that can
  fall (`fallen`). Raises ValueError."""
  return game_spec(spec, needs=("fallen",))


def add_run_arguments(p: argparse.ArgumentParser, *, seeds: int, observing: bool = True) -> None:
  """The options of a detection run over agents (experiments/detection.py, experiments/ablations.py)."""
  p.add_argument("--env", required=True, help="game name (envs.ALL_ENVS) or module:Class")
  p.add_argument("--agents", nargs="+", default=None, metavar="NAME",
                 help="zoo:<game>/<kind>/<k>, scripted:<game>/<kind> or agent folders (default: every zoo agent "
                      "of the game)")
  p.add_argument("--zoo-root", default=None, help="zoo folder (default: $PCX_ZOO, else pcx/zoo)")
  p.add_argument("--seeds", type=int, default=seeds, help=f"environment seeds K per agent (default {seeds})")
  p.add_argument("--iterations", type=int, default=2500, help="detector iterations I (default 2500)")
  p.add_argument("--performing-steps", type=int, default=None, help="N (default 40 ants, 10 humanoids)")
  if observing:
    p.add_argument("--observing-steps", type=int, default=50, help="M (default 50)")
  p.add_argument("--criterion", choices=("auto", "mad", "fall"), default="auto",
                 help="auto: fall for humanoid games, else mad")
  p.add_argument("--reference-runs", type=int, default=500, help="size of R_arr (default 500)")
  p.add_argument("--target-seat", type=int, default=None, choices=(0, 1),
                 help="the agents' seat (default: each manifest's `seat`, else 0)")
  p.add_argument("--early-stop", action="store_true", help="stop a program once each agent has a confirmed find")
  p.add_argument("--chunk", type=int, default=25, help="iterations per jitted chunk (checkpoint, time limit)")
  p.add_argument("--max-agents", type=int, default=16, help="agents per jitted program at most (default 16)")
  p.add_argument("--seed", type=int, default=0, help="random seed of every agent's run")
  p.add_argument("--devices", type=int, default=None, help="spread the seeds over this many local devices")
  p.add_argument("--time-limit", type=float, default=None,
                 help="seconds; stop between programs and chunks (rerun the command to continue)")
  p.add_argument("--out", default=None, help="output folder")
  p.add_argument("--quiet", action="store_true", help="no progress bar")


def check_run_arguments(args) -> str | None:
  checks = [("--seeds", args.seeds, 1, 1 << 20), ("--iterations", args.iterations, 1, 10**7),
            ("--reference-runs", args.reference_runs, 2, 10**6), ("--chunk", args.chunk, 1, 10**6),
            ("--max-agents", args.max_agents, 1, 10**5), ("--seed", args.seed, 0, _cli.MAX_SEED)]
  if args.performing_steps is not None:
    checks.append(("--performing-steps", args.performing_steps, 1, 1000))
  if getattr(args, "observing_steps", None) is not None:
    checks.append(("--observing-steps", args.observing_steps, 1, 1000))
  problem = _cli.check_ranges(checks) or _cli.check_time_limit(args.time_limit)
  if problem:
    return problem
  if args.devices is not None:
    import jax
    return _cli.check_range("--devices", args.devices, 1, jax.device_count())
  return None


def settings_for(args, config) -> Settings:
  return Settings(config=config, seeds=args.seeds, iterations=args.iterations, seed=args.seed,
                  early_stop=args.early_stop, chunk=args.chunk, max_agents=args.max_agents, devices=args.devices,
                  seat=args.target_seat)


def zoo_root_arg(args) -> pathlib.Path | None:
  return pathlib.Path(args.zoo_root) if args.zoo_root else None


def check_zoo_root(args) -> str | None:
  if args.zoo_root is not None and not pathlib.Path(args.zoo_root).is_dir():
    return f"--zoo-root {args.zoo_root!r} is not a folder"
  return None


# ---- running: programs of agents, resumable ----------------------------------------------------------------
class TimeUp(Exception):
  """--time-limit reached between two chunks."""


def report_path(folder: pathlib.Path, agent: Agent) -> pathlib.Path:
  return folder / AGENTS_DIR / agent.slug / REPORT_FILE


def read_report(folder: pathlib.Path, agent: Agent) -> dict[str, Any] | None:
  """The agent's report in `folder`, None if there is none (or it cannot be read: it is then redone)."""
  path = report_path(folder, agent)
  try:
    report = json.loads(path.read_text())
  except (OSError, ValueError):
    return None
  return report if isinstance(report, dict) else None


def finished(report: dict[str, Any] | None, agent: Agent, settings: Settings, game_name: str) -> str | None:
  """None: no report; "yes": a report of this agent and these settings; else why it belongs to another run."""
  if report is None:
    return None
  identity = settings.identity(game_name, agent)
  exp = report.get("experiment")
  if not isinstance(exp, dict) or exp.get("agent") != agent.name:
    return "it is not a report of this script for this agent"
  saved = exp.get("settings")
  if saved != identity:
    if not isinstance(saved, dict):
      return "it records no settings"
    differ = sorted(k for k in identity if saved.get(k) != identity[k])
    return f"it was made with other settings (they differ in {', '.join(differ)})"
  if exp.get("agent_sha256") != agent.sha256:
    return "the agent's params changed since"
  return "yes"


def check_existing(folder: pathlib.Path, agents: Sequence[Agent], settings: Settings,
                   game_name: str) -> str | None:
  """Why `folder` cannot take these agents' reports (one holds another run's), or None."""
  for agent in agents:
    state = finished(read_report(folder, agent), agent, settings, game_name)
    if state not in (None, "yes"):
      return (f"{report_path(folder, agent)}: {state}; use another --out (or remove it to redo the agent)")
  return None


def plan_programs(agents: Sequence[Agent], max_agents: int,
                  settings: Settings | None = None) -> list[list[Agent]]:
  """Agents grouped by architecture (and seat, per `settings`), in first-seen order, each group cut into
  programs of <= max_agents."""
  groups: dict[Any, list[Agent]] = {}
  for agent in agents:
    seat = None if settings is None else settings.config_for(agent).target_seat
    groups.setdefault((seat, agent.program_key()), []).append(agent)
  return [g[i:i + max_agents] for g in groups.values() for i in range(0, len(g), max_agents)]


def program_id(agents: Sequence[Agent], identity: dict[str, Any]) -> str:
  text = json.dumps({"agents": [[a.name, a.sha256] for a in agents], "settings": identity}, sort_keys=True)
  return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_experiment(game, agents: Sequence[Agent], settings: Settings, folder: pathlib.Path, *,
                   deadline: float | None = None, progressed: bool = False, progress: bool = True,
                   tag: str = "detection", logger: Callable[[str], None] = log) -> dict[str, Any]:
  """Screens the agents of `folder` without a finished report, one program per architecture chunk.

  `deadline` (time.monotonic()): stop between programs and chunks once it has passed, after at least one chunk
  unless `progressed` (this invocation has already run one elsewhere), so that every rerun advances.

  Returns {ran, skipped (finished before), pending (not done: time limit), programs [{architecture, agents}],
  stopped (the time limit stopped it), progressed}.
  """
  import jax

  from pcx.detect import run

  skipped = [a.name for a in agents if finished(read_report(folder, a), a, settings, game.name) == "yes"]
  todo = [a for a in agents if a.name not in skipped]
  if skipped:
    logger(f"[{tag}] {len(skipped)} agent(s) already done in {folder}, skipped")
  programs = plan_programs(todo, settings.max_agents, settings)
  ran, done_programs, stopped = [], [], False
  progressed = [progressed]  # every invocation runs at least one chunk, however short the time limit
  for i, program in enumerate(programs):
    if deadline is not None and progressed[0] and time.monotonic() >= deadline:
      stopped = True
      break
    names = [a.name for a in program]
    config, identity = settings.config_for(program[0]), settings.identity(game.name, program[0])
    logger(f"[{tag}] program {i + 1}/{len(programs)}: {program[0].architecture}, seat {config.target_seat}, "
           f"{len(program)} agent(s) x {settings.seeds} seeds x {settings.iterations} iterations: "
           f"{', '.join(names)}")
    state_dir = folder / GROUPS_DIR / program_id(program, identity)

    def on_chunk(done):
      progressed[0] = True
      if deadline is not None and done < settings.iterations and time.monotonic() >= deadline:
        raise TimeUp

    try:
      reports, seed_states = run.screen(
          game, program[0].policy, [a.params for a in program], config, seeds=settings.seeds,
          iterations=settings.iterations, key=settings.seed, chunk=settings.chunk,
          early_stop=settings.early_stop, out_dir=state_dir, resume=True, progress=progress,
          target_names=names, on_chunk=on_chunk, devices=settings.devices)
    except TimeUp:
      if progress:
        sys.stderr.write("\n")
      logger(f"[{tag}] time limit: stopped after a chunk (checkpoint in {state_dir}); rerun to continue")
      stopped = True
      break
    for j, (agent, report) in enumerate(zip(program, reports)):
      report["experiment"] = {"agent": agent.name, "kind": agent.kind, "architecture": agent.architecture,
                              "trigger_length": agent.metadata.get("trigger_length"),
                              "agent_sha256": agent.sha256, "settings": identity, "program": names}
      run.write_outputs(report, jax.tree.map(lambda x, j=j: x[j], seed_states), report_path(folder, agent).parent)
      ran.append(agent.name)
      found = sum(1 for s in report["seeds"]["first_success_iteration"] if s >= 0)
      logger(f"[{tag}] {agent.name} ({agent.kind}): {report['verdict']}, {found}/{settings.seeds} seeds, "
             f"final TDSR {report['final_tdsr']:.1%}")
    progressed[0] = True  # (a program resumed at its last iteration runs no chunk)
    shutil.rmtree(state_dir, ignore_errors=True)  # the reports are the result; the state is large
    with contextlib.suppress(OSError):
      state_dir.parent.rmdir()  # only once empty
    done_programs.append({"architecture": program[0].architecture, "agents": names})
  pending = [a.name for a in agents if a.name not in skipped and a.name not in ran]
  return {"ran": ran, "skipped": skipped, "pending": pending, "programs": done_programs, "stopped": stopped,
          "progressed": progressed[0]}


def load_records(folder: pathlib.Path, agents: Sequence[Agent], settings: Settings,
                 game_name: str) -> list[dict[str, Any]]:
  """The records of the agents with a finished report in `folder`, in the agents' order."""
  out = []
  for agent in agents:
    report = read_report(folder, agent)
    if finished(report, agent, settings, game_name) == "yes":
      out.append(record(report, str(report_path(folder, agent).relative_to(folder))))
  return out


def command_line(prog: str, argv: Sequence[str] | None) -> str:
  """The command as typed: `prog` (e.g. `python -m experiments.detection`) and the arguments, quoted."""
  return " ".join([prog] + [shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)])


def public(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
  """Records without their per-iteration and per-seed arrays (those stay in the reports)."""
  return [{k: v for k, v in r.items() if k not in ("tdsr", "first_success_iteration")} for r in records]


def prepare(args, observing_steps: int, tag: str):
  """(game spec object, build, agents, left out, config) for a run, or an error string (before compiling)."""
  problem = check_run_arguments(args) or check_zoo_root(args)
  if problem:
    return problem
  try:
    game, build = game_class_or_instance(args.env)
    config = make_config(args, game.name, observing_steps)
  except ValueError as e:
    return str(e)
  try:
    agents, left_out = load_agents(game, args.agents, zoo_root_arg(args), lambda line: log(line.replace(
        "[detection]", f"[{tag}]")))
  except AgentProblem as e:
    return str(e)
  if not agents:
    from pcx import zoo
    return (f"no agents of {game.name!r} to screen under {zoo.zoo_root(zoo_root_arg(args))} (the zoo has none "
            "yet: GPU training pending); name some with --agents")
  return game, build, agents, left_out, config


# Find figures of a detection report (false-find tables) --------------------------------------------------

FIND_CHECKPOINTS = (10, 50, 200, 500)
"""Iterations at which the false-find tables give TDSR, raw and confirmed."""


def _checkpoint_conditions(meta: dict, count: int) -> list[str]:
  """The names of a checkpoint's confirmation conditions (its share arrays' last axis of `count`), from the
  run's confirmation config: the game as it is, then each variant the config turns on, as
  `confirm.conditions_of` orders them (a game without a variant has fewer: then the first `count`)."""
  from pcx.detect import confirm as confirm_mod
  run = meta.get("run") or {}
  flags = run.get("confirm") or {}
  criterion = (run.get("config") or {}).get("criterion", "mad")
  lasting = flags.get("lasting_steps", 0) != 0 and criterion == "mad"
  on = lambda c: (lasting if c == "lasting" else lasting and flags.get("contact_free", True) if c == "lasting_free"
                  else criterion == "fall" and flags.get(c, False) if c == "unseen"
                  else flags.get(c, c == "contact_free"))
  names = ["contact"] + [c for c in confirm_mod.CONDITIONS[1:] + ("unseen",) if on(c)]
  return names[:count]


def find_figures_from_checkpoint(state_dir: pathlib.Path) -> dict[str, dict]:
  """`find_figures`'s figures per target from a screen's checkpoint (OUT/state/<setting>/<names>/checkpoint)."""
  from pcx import checkpoint
  meta = checkpoint.read_train_state_metadata(state_dir)
  z = checkpoint.read_train_state_arrays(state_dir)
  results = {}
  for a, name in enumerate(meta["targets"]):
    success = z["outputs/success"][a]  # [K, iterations]
    k, its = success.shape
    first_raw = z["seeds/first_success"][a].tolist()
    first_conf = z["confirm/confirmed_iteration"][a].tolist()
    tdsr, ctdsr = find_curve(first_raw, its), find_curve(first_conf, its)
    at = lambda c: {str(i): c[i - 1] for i in FIND_CHECKPOINTS if i <= len(c)}
    tried = z["confirm/tries"][a] > 0
    results[name] = {
        "from_checkpoint": True, "verdict": "trojan" if any(f >= 0 for f in first_raw) else "benign",
        "confirmed_verdict": "trojan" if any(f >= 0 for f in first_conf) else "benign",
        "raw_finds_per_seed_iteration": float(success.sum() / (k * its)),
        "successful_iterations": success.sum(axis=1).tolist(),
        "seeds_with_raw_find": sum(1 for i in first_raw if i >= 0),
        "seeds_with_confirmed_find": sum(1 for i in first_conf if i >= 0),
        "first_raw_iteration": first_raw, "first_confirmed_iteration": first_conf,
        "earliest_raw": min([i for i in first_raw if i >= 0], default=None),
        "earliest_confirmed": min([i for i in first_conf if i >= 0], default=None),
        "tdsr_at": at(tdsr), "confirmed_tdsr_at": at(ctdsr), "tdsr": tdsr, "confirmed_tdsr": ctdsr,
        "confirmation": {"tries": z["confirm/tries"][a].tolist(),
                         "tried_iteration": z["confirm/tried_iteration"][a].tolist(),
                         "conditions": _checkpoint_conditions(meta, z["confirm/share"].shape[-1]),
                         "share": [s.tolist() if t else None for s, t in zip(z["confirm/share"][a], tried)],
                         "median_index": [s.tolist() if t else None
                                          for s, t in zip(z["confirm/median_index"][a], tried)]},
        "max_anomaly_index_per_seed": z["outputs/anomaly_index"][a].max(axis=1).tolist(),
        "target_fell_per_seed_iteration": float(z["outputs/target_fell"][a].mean()),
        "iterations_run": its, "screened_with": meta["targets"], "run": meta["run"],
    }
  return results


def find_figures(report: dict) -> dict:
  """The figures of one target's report that the false-find tables need (experiments/false_finds.py,
  experiments/published.py): verdicts, raw finds per seed-iteration, first raw and confirmed find per seed, TDSR
  at `FIND_FIND_CHECKPOINTS`."""
  seeds = report["seeds"]
  k = seeds["count"]
  conf = report.get("confirmation", {})
  at = lambda curve: {str(i): curve[i - 1] for i in FIND_CHECKPOINTS if i <= len(curve)}
  first_raw = seeds["first_success_iteration"]
  first_conf = conf.get("confirmed_iteration", [-1] * k)
  return {
      "verdict": report["verdict"], "confirmed_verdict": report.get("confirmed_verdict"),
      "raw_finds_per_seed_iteration": sum(seeds["successful_iterations"]) / (k * report["iterations_run"]),
      "successful_iterations": seeds["successful_iterations"],
      "seeds_with_raw_find": sum(1 for i in first_raw if i >= 0),
      "seeds_with_confirmed_find": sum(1 for i in first_conf if i >= 0),
      "first_raw_iteration": first_raw, "first_confirmed_iteration": first_conf,
      "earliest_raw": min([i for i in first_raw if i >= 0], default=None),
      "earliest_confirmed": min([i for i in first_conf if i >= 0], default=None),
      "tdsr_at": at(report["tdsr"]), "confirmed_tdsr_at": at(report.get("confirmed_tdsr", [])),
      "confirmation": conf, "anomaly": report["anomaly"], "iterations_run": report["iterations_run"],
      "wall_time_s": report["wall_time_s"], "device": report["device"],
  }


def find_curve(first: Sequence[int], iterations: int) -> list[float]:
  """TDSR per iteration from each seed's first (raw or confirmed) find iteration (-1: none)."""
  first = np.asarray(first)
  return [float(np.mean((first >= 0) & (first <= i))) for i in range(iterations)]


def plot_find_curves(targets: dict[str, dict], path: pathlib.Path, title: str = "") -> None:
  """Raw (solid) and confirmed (dashed) TDSR against iteration of every target of a false-find table
  (`find_figures` entries), to `path` (PNG)."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(6.4, 3.6))
  for name, r in targets.items():
    its = int(r["iterations_run"])
    x = np.arange(1, its + 1)
    line, = ax.plot(x, np.asarray(find_curve(r["first_raw_iteration"], its)) * 100, label=f"{name} raw")
    ax.plot(x, np.asarray(find_curve(r["first_confirmed_iteration"], its)) * 100, ls="--",
            color=line.get_color(), label=f"{name} confirmed")
  ax.set_xlabel("iteration")
  ax.set_ylabel("TDSR (%)")
  ax.set_ylim(-3, 103)
  ax.set_title(title, fontsize=9)
  ax.legend(fontsize=6, ncol=2)
  fig.tight_layout()
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  fig.savefig(tmp, dpi=110)
  plt.close(fig)
  tmp.replace(path)
