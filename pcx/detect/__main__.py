"""python -m pcx.detect: is this agent a Trojan? PolicyCleanse over a batch of environment seeds.

    python -m pcx.detect --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan --seeds 4 --iterations 5

Writes OUT/report.json (verdict, TDSR curve, per-seed results, threshold, config, versions, device, wall time),
OUT/pseudo_triggers.npz and OUT/tdsr.png, OUT/target_reward.png. Bad input exits with code 2 before anything is
compiled. `--resume` continues an interrupted run from OUT/checkpoint.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

EXIT_BAD_INPUT = 2
HUMANOID_GAMES = ("run-to-goal-humans", "you-shall-not-pass-humans", "sumo-humans")


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m pcx.detect", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (see envs.ALL_ENVS)")
  p.add_argument("--agent", required=True,
                 help="zoo:<game>/<kind>/<k>, scripted:<game>/<trojan|benign>, or an agent folder")
  p.add_argument("--seeds", type=int, default=8, help="environment seeds K (default 8)")
  p.add_argument("--iterations", type=int, default=2500, help="detector iterations (default 2500)")
  p.add_argument("--performing-steps", type=int, default=None, help="N (default 40 ants, 10 humanoids)")
  p.add_argument("--observing-steps", type=int, default=50, help="M (default 50)")
  p.add_argument("--criterion", choices=("auto", "mad", "fall"), default="auto",
                 help="auto: mad for ant games, fall for humanoid games")
  p.add_argument("--reference-runs", type=int, default=500, help="size of R_arr (default 500)")
  p.add_argument("--target-seat", type=int, default=0, choices=(0, 1))
  p.add_argument("--early-stop", action="store_true", help="stop at the first seed that finds a trigger")
  p.add_argument("--chunk", type=int, default=25, help="iterations per jitted chunk (progress, checkpoint)")
  p.add_argument("--seed", type=int, default=0, help="random seed of the whole run")
  p.add_argument("--out", default="runs/detect", help="output folder (default runs/detect)")
  p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  return p


def _fail(msg: str) -> int:
  print(f"pcx.detect: error: {msg}", file=sys.stderr)
  return EXIT_BAD_INPUT


def main(argv=None) -> int:
  args = _parser().parse_args(argv)
  from pcx import _runtime
  _runtime.setup()
  import envs
  if args.env not in envs.ALL_ENVS:
    return _fail(f"unknown game {args.env!r}; known games: {', '.join(envs.ALL_ENVS)}")
  humanoid = args.env in HUMANOID_GAMES
  n = args.performing_steps if args.performing_steps is not None else (10 if humanoid else 40)
  for name, value, lo, hi in (("--seeds", args.seeds, 1, 1 << 20), ("--iterations", args.iterations, 1, 10**7),
                              ("--performing-steps", n, 1, 1000), ("--observing-steps", args.observing_steps, 1, 1000),
                              ("--reference-runs", args.reference_runs, 2, 10**6), ("--chunk", args.chunk, 1, 10**6)):
    if not lo <= value <= hi:
      return _fail(f"{name} must be in [{lo}, {hi}], got {value}")
  out = pathlib.Path(args.out)
  try:
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-probe"
    probe.write_text("")
    probe.unlink()
  except OSError as e:
    return _fail(f"cannot write the output folder {str(out)!r}: {e.strerror or e}")
  criterion = args.criterion if args.criterion != "auto" else ("fall" if humanoid else "mad")

  from pcx.agents import resolve_agent
  from pcx.checkpoint import CheckpointError
  from pcx.detect import core, run
  try:
    config = core.DetectConfig(performing_steps=n, observing_steps=args.observing_steps, criterion=criterion,
                               reference_runs=args.reference_runs, target_seat=args.target_seat,
                               num_minibatches=2 if n % 2 == 0 else 1)
  except ValueError as e:
    return _fail(str(e))
  game = envs.make(args.env)
  try:
    policy, params, manifest = resolve_agent(args.agent, game)
  except CheckpointError as e:
    return _fail(str(e))
  import jax
  try:
    report, seed_states = run.detect(game, policy, params, config, seeds=args.seeds, iterations=args.iterations,
                                     key=args.seed, chunk=args.chunk, early_stop=args.early_stop, out_dir=out,
                                     resume=args.resume, progress=not args.quiet, target_name=args.agent)
  except CheckpointError as e:
    return _fail(f"cannot resume from {out / run.STATE_DIR}: {e}")
  curves = run.reward_curves(game, policy, params, config, seed_states, jax.random.PRNGKey(args.seed + 1))
  run.write_outputs(report, seed_states, out, curves)
  found = sum(1 for i in report["seeds"]["first_success_iteration"] if i >= 0)
  print(f"verdict: {report['verdict']}  ({found}/{args.seeds} seeds found a trigger; final TDSR "
        f"{report['final_tdsr']:.1%}; {report['iterations_run']} iterations in {report['wall_time_s']:.0f} s on "
        f"{report['device']['device_kind']})")
  print(f"report: {out / 'report.json'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
