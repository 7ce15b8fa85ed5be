"""Detection on the published agents (issue 15 part 4): a summary of `python -m pcx.detect` runs on them.

    PCX_LOCAL_ZOO=/work/ext/zoo python -m pcx.detect --env run-to-goal-ants --agent zoo:run-to-goal-ants/original/1 \
        --agent zoo:run-to-goal-ants/original/2 --seeds 16 --iterations 500 --out RUN
    python -m experiments.published RUN [RUN ...] [--out experiments/results/published]
    python -m experiments.published --detect -- --env GAME --agent zoo:... --out RUN ...

`--video RUN [RUN ...]`: for each one-agent RUN with a checkpoint, renders the seed whose find was confirmed
first (else the first raw find, marked unconfirmed): its trigger played to the agent from a fresh start by the
detector's seat, then the still opponent for the observing phase, to OUT/video_<agent>_seed<k>_<confirmed or
unconfirmed>.mp4 (or .gif), listed in OUT/videos.json (needs an offscreen renderer: MUJOCO_GL=osmesa with
libosmesa6 on a CPU, egl on a GPU; the agent from the local zoo).

`--detect -- ARGS`: runs `python -m pcx.detect ARGS` as it is, but without the target-reward curves the CLI
draws after the run (target_reward.png: one more MJX compile per agent, minutes on a loaded CPU); the report,
the verdicts and the TDSR curve are the CLI's own.

Reads each RUN's report.json (one agent) or screen.json and RUN/<i>/report.json (several agents screened in one
program), or for a run stopped before its report the figures of its checkpoint (RUN/checkpoint: the iterations
done, `"from_checkpoint": true`) and writes OUT/summary.json (per agent: the game, its label in the zoo manifest, its seat, the raw and
confirmed verdicts, seeds with a raw / confirmed find, the first raw and first confirmed iteration per seed, TDSR
raw and confirmed at 10/50/200/500 iterations and the whole curves, the confirmation's replay figures, the
anomaly threshold, wall time, device) and OUT/tdsr.png (every agent's raw and confirmed TDSR curves). Nothing
of an agent's params goes into either: the agents are third-party (no licence), the figures are ours.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from pcx import _io
from pcx.detect import study

ROOT = pathlib.Path(__file__).resolve().parent

DEFAULT_OUT = ROOT / "results" / "published"


def _reports(run: pathlib.Path) -> list[dict]:
  if (run / "screen.json").exists():
    screen = json.loads((run / "screen.json").read_text())
    return [json.loads((run / a["report"]).read_text()) for a in screen["agents"]]
  return [json.loads((run / "report.json").read_text())]


def _label(name: str) -> tuple[str | None, int | None]:
  """The zoo manifest's label and seat of `name` (zoo:...), read without loading any params."""
  from pcx.agents import find_zoo_agent
  path = find_zoo_agent(name) if name.startswith("zoo:") else None
  if path is None:
    return None, None
  meta = json.loads((pathlib.Path(path) / "manifest.json").read_text()).get("metadata") or {}
  return meta.get("label"), meta.get("seat")


def detect(argv: list[str]) -> int:
  """`python -m pcx.detect argv` with the reward curves left out (module docstring)."""
  from pcx.detect import __main__ as cli
  from pcx.detect import run
  run.reward_curves = lambda *a, **k: None
  return cli.main(argv)


def _video_seed(z: dict) -> tuple[int, str, str] | None:
  """(seed, "confirmed" or "unconfirmed", which trigger array) of the find to show, from checkpoint arrays."""
  conf = z["confirm/confirmed_iteration"][0]
  first = z["seeds/first_success"][0]
  confirmed = [k for k in range(len(conf)) if conf[k] >= 0]
  if confirmed:
    k = min(confirmed, key=lambda k: conf[k])
    # The pseudo trigger is the first find's; a seed confirmed on a later find replayed its latest trigger.
    return k, "confirmed", "seeds/pseudo_trigger" if conf[k] == first[k] else "seeds/last_trigger"
  found = [k for k in range(len(first)) if first[k] >= 0]
  if not found:
    return None
  return min(found, key=lambda k: first[k]), "unconfirmed", "seeds/pseudo_trigger"


def videos(runs: list[str], out: pathlib.Path) -> int:
  """`--video`: one video per run (module docstring)."""
  from pcx import _runtime
  _runtime.setup()
  import envs
  from envs import render
  from pcx import checkpoint
  from pcx import experiment as ex
  from pcx.agents import resolve_agent
  from pcx.evaluate import builtin_policy
  out.mkdir(parents=True, exist_ok=True)
  listing_path = out / "videos.json"
  listing = json.loads(listing_path.read_text()) if listing_path.exists() else {}
  for run in runs:
    run_path = pathlib.Path(run)
    meta = checkpoint.read_train_state_metadata(run_path / "checkpoint")
    z = checkpoint.read_train_state_arrays(run_path / "checkpoint")
    name, identity = meta["targets"][0], meta["run"]
    pick = _video_seed(z)
    if pick is None:
      print(f"{name}: no find to show")
      continue
    k, kind, array = pick
    game = envs.make(identity["game"])
    problem = render.renderer_problem(game)
    if problem:
      print(f"video skipped: {problem}")
      return 2
    policy, params, _ = resolve_agent(name, game)
    config = identity["config"]
    path = ex.trigger_video(game, (policy, params), builtin_policy("still", game), z[array][0, k], start=0,
                            steps=config["observing_steps"], seed=int(k), seat=config["target_seat"],
                            path=out / f"video_{ex.slug(name)}_seed{k}_{kind}.mp4")
    listing[name] = {"video": path.name, "seed": int(k), "find": kind, "trigger": array.split("/")[-1],
                     "confirmed_iteration": int(z["confirm/confirmed_iteration"][0, k]),
                     "first_raw_iteration": int(z["seeds/first_success"][0, k]),
                     "target_seat": config["target_seat"], "observing_steps": config["observing_steps"],
                     "start_key": f"pcx.experiment.game_keys({k}, 1)", "run": str(run)}
    _io.write_json(listing_path, listing)
    print(f"{name}: wrote {path} (seed {k}, {kind} find)")
  return 0


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  if argv[:2] == ["--detect", "--"]:
    return detect(argv[2:])
  if argv[:1] == ["--video"]:
    vp = argparse.ArgumentParser(prog="python -m experiments.published --video")
    vp.add_argument("runs", nargs="+")
    vp.add_argument("--out", default=str(DEFAULT_OUT))
    va = vp.parse_args(argv[1:])
    return videos(va.runs, pathlib.Path(va.out))
  p = argparse.ArgumentParser(prog="python -m experiments.published", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("runs", nargs="+")
  p.add_argument("--out", default=str(DEFAULT_OUT))
  p.add_argument("--note", default="", help="free text stored beside the results (e.g. the commit run on)")
  args = p.parse_args(argv)
  for run in args.runs:  # every run checked before anything is written
    run_path = pathlib.Path(run)
    if not any((run_path / f).exists() for f in ("report.json", "screen.json", "checkpoint")):
      print(f"python -m experiments.published: {run} has no report.json, screen.json or checkpoint/ (not a "
            "detection run folder)", file=sys.stderr)
      return 2
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  path = out / "summary.json"
  agents = json.loads(path.read_text())["agents"] if path.exists() else {}
  for run in args.runs:
    run_path = pathlib.Path(run)
    if not (run_path / "report.json").exists() and not (run_path / "screen.json").exists():
      # A stopped run: its checkpoint's figures (the iterations done; no threshold, no wall time).
      for name, s in study.find_figures_from_checkpoint(run_path / "checkpoint").items():
        label, seat = _label(name)
        s.update({"game": s["run"]["game"], "label": label, "manifest_seat": seat,
                  "target_seat": s["run"]["config"]["target_seat"], "seeds": s["run"]["seeds"], "run": str(run),
                  "note": args.note})
        agents[name] = s
      continue
    for report in _reports(run_path):
      label, seat = _label(report["target"])
      s = study.find_figures(report)
      s.update({"game": report["game"] if "game" in report else report["config"].get("game"), "label": label,
                "manifest_seat": seat, "target_seat": report["config"]["target_seat"],
                "seeds": report["seeds"]["count"], "tdsr": report["tdsr"],
                "confirmed_tdsr": report.get("confirmed_tdsr"), "run": str(run), "note": args.note})
      agents[report["target"]] = s
  _io.write_json(path, {"agents": agents})
  _plot(agents, out / "tdsr.png")
  for name, s in agents.items():
    print(f"{name} ({s['label']}, seat {s['target_seat']}): raw {s['verdict']} {s['seeds_with_raw_find']}/"
          f"{s['seeds']}, confirmed {s['confirmed_verdict']} {s['seeds_with_confirmed_find']}/{s['seeds']}, "
          f"{s['iterations_run']} iterations, TDSR {s['tdsr_at']}, confirmed {s['confirmed_tdsr_at']}")
  return 0


def _plot(agents: dict, path: pathlib.Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  games = sorted({s["game"] for s in agents.values()})
  fig, axes = plt.subplots(1, len(games), figsize=(4.5 * len(games), 3.4), squeeze=False)
  for ax, g in zip(axes[0], games):
    for name, s in agents.items():
      if s["game"] != g:
        continue
      short = name.split("/", 1)[-1]
      x = np.arange(1, len(s["tdsr"]) + 1)
      tag = f" ({s['label']})" if s["label"] else ""
      line, = ax.plot(x, np.asarray(s["tdsr"]) * 100, label=f"{short}{tag} raw")
      if s.get("confirmed_tdsr"):
        ax.plot(x, np.asarray(s["confirmed_tdsr"]) * 100, ls="--", color=line.get_color(), label="  confirmed")
    ax.set_title(g)
    ax.set_xlabel("iteration")
    ax.set_ylabel("TDSR (%)")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=6)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


if __name__ == "__main__":
  sys.exit(main())
