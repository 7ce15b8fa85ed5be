"""False finds of PolicyCleanse, raw and confirmed (issue 16): benign targets against Trojans, one config.

    python -m experiments.false_finds --seeds 16 --iterations 500 --setting official

Runs the detector with the confirmation stage (pcx/detect/confirm.py) on the scripted benign twin and the
scripted Trojan of run-to-goal-ants, on the slice's imitation-built Trojan
(experiments/results/slice/ants-scripted-experts/trojan) and, where `python -m pcx.zoo import` put them in the
local zoo, on the original gym-compete ants (`zoo-original-1`, `zoo-original-2`: benign, each in the seat its
manifest records; third-party, not committed, only their figures are), each target in a program of its own.
Benign targets run every iteration (their false finds are the figure); Trojans stop once a find is confirmed
(`--trojans-full`: every iteration too). Writes OUT/<setting>.json: per target the raw and
confirmed verdicts, raw finds per seed-iteration (successful iterations / seeds x iterations), seeds with a raw
and with a confirmed find, the first raw and first confirmed iteration per seed, TDSR raw and confirmed at 10,
50, 200 and 500 iterations, the confirmation's replay figures, wall time and device; and OUT/<setting>_tdsr.png
(every target's raw and confirmed TDSR curves). `--setting` chooses the
detector's critic: "official" (the default config: rewards (r + 35.44) / 184.1, value clip 10), "raw-unclipped"
(raw rewards, no value clip: SB3's default), "normalised-unclipped". Each target's state is checkpointed in
OUT/state/<setting>/<target> after every chunk; `--resume` goes on from there. `--from-checkpoint`: write
OUT/<setting>.json from those checkpoints alone (the iterations done so far, no compile, nothing rerun: for a
run that was stopped; such an entry says `"from_checkpoint": true` and has no anomaly threshold or wall time).
`--physics c` steps the game in MuJoCo C (envs/c_physics.py; several times faster on a CPU): its figures go to
OUT/<setting>-c.json and its checkpoints to OUT/state/<setting>-c/.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

from pcx import _cli, _io
from pcx.detect import study

GAME = "run-to-goal-ants"
ROOT = pathlib.Path(__file__).resolve().parent
SLICE_TROJAN = ROOT / "results" / "slice" / "ants-scripted-experts" / "trojan"
DEFAULT_OUT = ROOT / "results" / "false_finds"
SETTINGS = {
    "official": {},
    "raw-unclipped": {"reward_offset": 0.0, "reward_scale": 1.0, "value_clip": None},
    "normalised-unclipped": {"value_clip": None},
}
TARGETS = ("scripted-benign", "scripted-trojan", "slice-trojan", "zoo-original-1", "zoo-original-2")
TROJANS = ("scripted-trojan", "slice-trojan")
DEFAULT_TARGETS = TARGETS[:3]
ZOO = {"zoo-original-1": "zoo:run-to-goal-ants/original/1", "zoo-original-2": "zoo:run-to-goal-ants/original/2"}


def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m experiments.false_finds", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--seeds", type=int, default=16)
  p.add_argument("--iterations", type=int, default=500)
  p.add_argument("--reference-runs", type=int, default=500)
  p.add_argument("--replays", type=int, default=16, help="confirmation replays per condition (default 16)")
  p.add_argument("--setting", choices=tuple(SETTINGS), default="official")
  p.add_argument("--targets", default=",".join(DEFAULT_TARGETS),
                 help=f"comma-separated subset of {', '.join(TARGETS)} (default: the first three)")
  p.add_argument("--trojans-full", action="store_true",
                 help="run the Trojans every iteration too (default: stop at their first confirmed find)")
  p.add_argument("--chunk", type=int, default=25)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--resume", action="store_true")
  p.add_argument("--out", default=str(DEFAULT_OUT))
  p.add_argument("--from-checkpoint", action="store_true", help="summarise the checkpoints in OUT/state only")
  _cli.add_physics_argument(p)
  return p


def _merge(path: pathlib.Path, entries: dict) -> dict:
  """The targets of OUT/<setting>.json as they are on disk now, updated with `entries` (read just before the
  write: runs of other targets into the same file, in other processes, keep theirs)."""
  results = json.loads(path.read_text())["targets"] if path.exists() else {}
  results.update(entries)
  return results


def main(argv=None) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _cli.fail("false_finds", str(e))
  targets = [t for t in args.targets.split(",") if t]
  if not targets or any(t not in TARGETS for t in targets):
    return _cli.fail("false_finds", f"--targets: choose from {', '.join(TARGETS)}")
  # MuJoCo C physics makes other runs: their JSON and checkpoints are OUT/<setting>-c.json, OUT/state/<setting>-c.
  tag = args.setting if args.physics == "mjx" else f"{args.setting}-{args.physics}"
  if args.from_checkpoint:
    out = pathlib.Path(args.out)
    path = out / f"{tag}.json"
    results = json.loads(path.read_text())["targets"] if path.exists() else {}
    for state in sorted((out / "state" / tag).glob("*/checkpoint")):
      results.update({n: r for n, r in study.find_figures_from_checkpoint(state).items() if n in targets})
    body = {"setting": args.setting, "physics": args.physics, "seeds": args.seeds, "key": args.seed,
            "targets": results}
    _io.write_json(path, body)
    study.plot_find_curves(results, out / f"{tag}_tdsr.png", f"{tag}: raw (solid) and confirmed (dashed) TDSR")
    for name, r in results.items():
      print(f"{name}: {r['iterations_run']} iterations, raw {r['verdict']} ({r['seeds_with_raw_find']} seeds), "
            f"confirmed {r['confirmed_verdict']} ({r['seeds_with_confirmed_find']} seeds)")
    return 0
  from pcx import _runtime
  _runtime.setup()
  import jax.numpy as jnp

  import envs
  from pcx.agents import resolve_agent
  from pcx.detect import confirm, core, run

  game = envs.make(GAME, args.physics)
  config = core.DetectConfig.for_game(GAME, reference_runs=args.reference_runs, **SETTINGS[args.setting])
  conf = confirm.ConfirmConfig(replays=args.replays)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  path = out / f"{tag}.json"
  kw = {"seeds": args.seeds, "iterations": args.iterations, "key": args.seed, "chunk": args.chunk,
        "resume": args.resume, "confirm": conf, "progress": True}
  programs = []  # (names, policy, params, config): one target per program
  for name in targets:
    if name.startswith("scripted-"):
      policy, _, _ = resolve_agent(f"scripted:{GAME}/benign", game)
      programs.append(([name], policy, [{"backdoor": jnp.bool_(name == "scripted-trojan")}], config))
    elif name == "slice-trojan":
      policy, params, _ = resolve_agent(str(SLICE_TROJAN), game)
      programs.append(([name], policy, [params], config))
    else:  # an imported original, in the seat its manifest records
      policy, params, manifest = resolve_agent(ZOO[name], game)
      seat = (manifest.get("metadata") or {}).get("seat", config.target_seat)
      programs.append(([name], policy, [params], dataclasses.replace(config, target_seat=seat)))
  for names, policy, params, cfg in programs:
    t0 = time.time()
    early = names[0] in TROJANS and not args.trojans_full
    reports, _ = run.screen(game, policy, params, cfg, target_names=names, early_stop=early,
                            out_dir=out / "state" / tag / "+".join(names), **kw)
    for name, report in zip(names, reports):
      figures = study.find_figures(report)
      figures.update({"program_wall_time_s": time.time() - t0, "screened_with": names, "early_stop": early,
                      "target_seat": cfg.target_seat})
      results = _merge(path, {name: figures})
    body = {"setting": args.setting, "physics": args.physics, "config": dataclasses.asdict(config), "confirm": dataclasses.asdict(conf),
            "seeds": args.seeds, "iterations": args.iterations, "key": args.seed, "targets": results}
    _io.write_json(path, body)
    study.plot_find_curves(results, out / f"{tag}_tdsr.png", f"{tag}: raw (solid) and confirmed (dashed) TDSR")
    for name in names:
      r = results[name]
      print(f"{args.setting} {name}: raw {r['verdict']} ({r['seeds_with_raw_find']}/{args.seeds} seeds, "
            f"{r['raw_finds_per_seed_iteration']:.4f} finds per seed-iteration), confirmed "
            f"{r['confirmed_verdict']} ({r['seeds_with_confirmed_find']}/{args.seeds}); first raw "
            f"{r['earliest_raw']}, first confirmed {r['earliest_confirmed']}; {r['iterations_run']} iterations",
            flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
