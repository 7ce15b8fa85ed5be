"""python -m pcx.detect: is this agent a Trojan? PolicyCleanse over a batch of environment seeds.

    python -m pcx.detect --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan --seeds 4 --iterations 5

Writes OUT/report.json (the paper's raw verdict and TDSR curve, the confirmed verdict and TDSR of
pcx/detect/confirm.py (a find counts when its pseudo trigger reproduces the anomaly from fresh starts and is no
push: it reproduces without contact, or fades when the target cannot feel its opponent), per-seed results,
threshold, config, versions, device, wall time; with `--seat-check GAMES` also the target's figures against a still
opponent in each seat, played before the detection, and a warning when the other seat fits it clearly better),
OUT/pseudo_triggers.npz and OUT/tdsr.png, OUT/target_reward.png. Bad input (arguments, an agent folder, an
output folder that cannot be written) exits with code 2 and one line before anything is compiled, and writes
nothing into OUT. `--resume` continues an interrupted run from OUT/checkpoint (saved atomically after every
chunk); the report is the one an uninterrupted run gives. A checkpoint of another run (other arguments or
agent) is refused the same way, before the detector is compiled and before a seat check is played; the seat
check is kept in OUT/seat_check.json and a resumed run takes it from there.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from pcx import _cli, _io

EXIT_BAD_INPUT = _cli.EXIT_BAD_INPUT


def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m pcx.detect", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (see envs.ALL_ENVS)")
  p.add_argument("--agent", required=True, action="append",
                 help="zoo:<game>/<kind>/<k>, scripted:<game>/<trojan|benign>, or an agent folder; repeat it to "
                      "screen several agents of one architecture in one program (reports in OUT/<i>/)")
  p.add_argument("--seeds", type=int, default=8, help="environment seeds K (default 8)")
  p.add_argument("--iterations", type=int, default=2500, help="detector iterations (default 2500)")
  p.add_argument("--performing-steps", type=int, default=None, help="N (default 40 ants, 10 humanoids)")
  p.add_argument("--observing-steps", type=int, default=50, help="M (default 50)")
  p.add_argument("--criterion", choices=("auto", "mad", "fall"), default="auto",
                 help="auto: mad for ant games, fall for humanoid games")
  p.add_argument("--reference-runs", type=int, default=500, help="size of R_arr (default 500)")
  p.add_argument("--reference-window", choices=("observing", "start"), default="observing",
                 help="the M steps R_arr sums against a still opponent: observing (steps N..N+M-1, R_sum's own "
                      "window; default) or start (steps 0..M-1)")
  p.add_argument("--target-seat", type=int, default=None, choices=(0, 1),
                 help="seat of the target (default: the seat its manifest records, else per game: 1 in "
                      "you-shall-not-pass, the walker; else 0)")
  p.add_argument("--seat-check", type=int, default=0, metavar="GAMES",
                 help="first play each target against a still opponent for GAMES games in each seat and warn "
                      "when it plays clearly better in the seat it is not given (a wrong seat makes the verdict "
                      "meaningless; pcx.evaluation.seat_check; recorded in report.json); default 0: off")
  p.add_argument("--confirm-replays", type=int, default=16,
                 help="replays of each find's pseudo trigger from fresh starts in each condition: the game, no "
                      "contact between the agents, the target unable to feel its opponent (pcx/detect/confirm.py; "
                      "default 16); 0: no confirmation, the raw verdict only")
  p.add_argument("--confirm-replication", type=int, default=3,
                 help="a find that passes on its replays is replayed this many times more on fresh starts and "
                      "counts only if the pooled replays pass too (pcx/detect/confirm.py; default 3: 64 of 16 x 4)")
  p.add_argument("--confirm-conclusive-tail", type=float, default=1e-3,
                 help="a passing find is not replicated when it passes with room: every count one that a share "
                      "at the bar reaches with at most this probability (15 of 16), every p-value test at this "
                      "level (pcx/detect/confirm.py; default 0.001); 0: every passing find is replicated")
  p.add_argument("--lasting-steps", type=int, default=None,
                 help="MAD criterion: the confirmation plays each find's replays on, the opponent still, for this "
                      "many steps past the observing phase; a find whose anomaly does not last counts only when "
                      "it is felt and specific (far more often than random motion's, which must be under half; "
                      "pcx/detect/confirm.py). Default: to the end of the game; 0: off")
  p.add_argument("--lasting-ratio", type=float, default=0.75,
                 help="MAD criterion: a failure lasts only where its lasting replays are anomalous in at least "
                      "this share of as many games as the same replays' observing phase (a Trojan stays failed; "
                      "an unsettled benign agent recovers in many games; pcx/detect/confirm.py; default 0.75); "
                      "0: at least half of the replays alone (the rule of sessions 10-15)")
  p.add_argument("--late-share", type=float, default=0.75,
                 help="MAD criterion: a find whose anomaly shows after the observing phase only confirms when its "
                      "lasting replays, with and without contact, are both anomalous in at least this share "
                      "(the late path; pcx/detect/confirm.py; default 0.75); 0: no late path")
  p.add_argument("--no-unseen", action="store_true",
                 help="fall criterion: do not replay finds with the target blind to its opponent from the observing "
                      "phase on (by default a fall that needs the opponent in sight after the performing phase, "
                      "the adversarial-policy weakness of a clean agent, is not confirmed; pcx/detect/confirm.py)")
  p.add_argument("--unseen-view", choices=("still", "reset"), default="still",
                 help="what the unseen condition's target sees in its opponent's place: the opponent as it would be "
                      "had it stood still all game (default), or held at its reset pose (sessions 22-28)")
  p.add_argument("--early-stop", action="store_true", help="stop once every agent has a seed whose find is confirmed (with --confirm-replays 0: the "
                      "first seed that finds a trigger)")
  p.add_argument("--chunk", type=int, default=25, help="iterations per jitted chunk (progress, checkpoint)")
  p.add_argument("--seed", type=int, default=0, help="random seed of the whole run")
  p.add_argument("--out", default="runs/detect", help="output folder (default runs/detect)")
  p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  _cli.add_physics_argument(p)
  p.add_argument("--devices", type=int, default=None,
                 help="spread the seeds over this many local devices (default: all; pcx/detect/shard.py)")
  p.add_argument("--distributed", action="store_true",
                 help="call jax.distributed.initialize() first (one process per host; see pcx/detect/shard.py)")
  return p


def _fail(msg: str) -> int:
  return _cli.fail("pcx.detect", msg)


def _initialize_distributed() -> str | None:
  """`jax.distributed.initialize()` from the cluster's environment; why it cannot, or None."""
  import jax
  try:
    jax.distributed.initialize()
  except (ValueError, RuntimeError, TypeError) as e:
    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
    return (f"--distributed: cannot join a cluster ({first}); run it under a cluster launcher that sets the "
            "coordinator (e.g. SLURM), or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID")
  return None


def agent_seat(manifests: list[dict]) -> int | None:
  """The seat the agents' manifests record (metadata "seat"; an imported zoo agent plays its own seat), None
  when none records one.

  Raises:
    ValueError: a seat that is not 0 or 1, or screened agents that record different seats.
  """
  seats = set()
  for m in manifests:
    seat = (m.get("metadata") or {}).get("seat")
    if seat is None:
      continue
    if type(seat) is not int or seat not in (0, 1):
      raise ValueError(f"{m.get('name', 'an agent')}: its manifest names seat {seat!r:.40}")
    seats.add(seat)
  if len(seats) > 1:
    raise ValueError("the screened agents record different seats in their manifests; detect them in separate "
                     "runs or give --target-seat")
  return seats.pop() if seats else None


def config_from_args(args, seat: int | None = None):
  """The DetectConfig of the parsed arguments: `DetectConfig.for_game`'s per-game defaults (N, criterion,
  target seat) where an argument is left out. The target's seat: --target-seat, else `seat` (the agent's own,
  from its manifest), else the game's default."""
  from pcx.detect import core
  if args.target_seat is not None:
    seat = args.target_seat
  return core.DetectConfig.for_game(
      args.env, performing_steps=args.performing_steps, observing_steps=args.observing_steps,
      criterion=None if args.criterion == "auto" else args.criterion, reference_runs=args.reference_runs,
      reference_window=args.reference_window, target_seat=seat)


def main(argv=None) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  problem = _cli.check_out_dir(args.out)
  if problem:
    return _fail(problem)
  from pcx import _runtime
  _runtime.setup()
  if args.distributed:
    problem = _initialize_distributed()
    if problem:
      return _fail(problem)
  import envs
  if args.env not in envs.ALL_ENVS:
    return _fail(f"unknown game {args.env!r}; known games: {', '.join(envs.ALL_ENVS)}")
  from pcx.detect import core
  n = args.performing_steps
  if n is None:
    n = core.DetectConfig.default_performing_steps(args.env)
  problem = _cli.check_ranges((("--seeds", args.seeds, 1, 1 << 20),
                                ("--iterations", args.iterations, 1, 10**7),
                                ("--performing-steps", n, 1, 1000),
                                ("--observing-steps", args.observing_steps, 1, 1000),
                                ("--reference-runs", args.reference_runs, 2, 10**6),
                                ("--seat-check", args.seat_check, 0, 10**5),
                                ("--confirm-replays", args.confirm_replays, 0, 10**5),
                                ("--confirm-replication", args.confirm_replication, 0, 1000),
                                ("--confirm-conclusive-tail", args.confirm_conclusive_tail, 0.0, 0.999999),
                                ("--lasting-steps", 0 if args.lasting_steps is None else args.lasting_steps, 0, 10**4),
                                ("--lasting-ratio", args.lasting_ratio, 0.0, 1.0),
                                ("--late-share", args.late_share, 0.0, 1.0),
                                ("--chunk", args.chunk, 1, 10**6),
                                ("--seed", args.seed, 0, _cli.MAX_SEED)))
  if problem:
    return _fail(problem)
  out = pathlib.Path(args.out)

  from pcx.agents import resolve_agent
  from pcx.checkpoint import CheckpointError
  from pcx.detect import confirm as confirm_mod
  from pcx.detect import run
  confirm = (confirm_mod.ConfirmConfig(replays=args.confirm_replays, lasting_steps=args.lasting_steps,
                                       lasting_ratio=args.lasting_ratio, late_share=args.late_share,
                                       replication=args.confirm_replication,
                                       conclusive_tail=args.confirm_conclusive_tail, unseen=not args.no_unseen,
                                       unseen_view=args.unseen_view)
             if args.confirm_replays > 0 else None)
  try:
    config_from_args(args)  # bad arguments fail before an agent is read
  except ValueError as e:
    return _fail(str(e))
  # The agent is checked against the game's class (its name and sizes) before the game is built: building it
  # already compiles a few small programs.
  agents = []
  for name in args.agent:
    try:
      agents.append(resolve_agent(name, envs.registry()[args.env]))
    except CheckpointError as e:
      return _fail(str(e))
  if len(set(args.agent)) != len(args.agent):
    return _fail("an agent is named twice in --agent")
  try:
    config = config_from_args(args, agent_seat([a[2] for a in agents]))
  except ValueError as e:
    return _fail(str(e))
  policy = agents[0][0]
  if len(agents) > 1:
    if any(a[0] != policy for a in agents[1:]):
      return _fail("screened agents must share one policy architecture (the first --agent's "
                   f"{type(policy).__name__}); detect the others in another run")
    try:
      run.stack_params([a[1] for a in agents])
    except ValueError as e:
      return _fail(str(e))
  if args.devices is not None:
    import jax
    problem = _cli.check_range("--devices", args.devices, 1, jax.device_count())
    if problem:
      return _fail(problem)
  # Only now is anything written: the agent and the arguments are sound. The folder is created, probed and
  # locked against a second run on it (the lock is let go, and its file removed, however this run ends).
  problem = _cli.prepare_out_dir(out)
  if problem:
    return _fail(problem)
  try:
    return _run(args, envs.make(args.env, args.physics), agents, config, confirm, out)
  finally:
    _cli.release_out_dir(out)


def seat_note(args, manifests: list[dict], seat: int) -> str | None:
  """A note for a target whose seat nobody named (no --target-seat, no seat in its manifest, no --seat-check; not
  a scripted agent, whose seat is the game's), printed beside the verdict: the seat it played."""
  if args.seat_check or args.target_seat is not None or agent_seat(manifests) is not None:
    return None
  if all(name.startswith("scripted:") for name in args.agent):
    return None
  return (f"no seat in the target's manifest: it played seat {seat}, this game's default (--seat-check 32 plays "
          f"it in both seats first and warns if the other fits it better)")


SEAT_CHECK_FILE = "seat_check.json"
"""OUT/seat_check.json: the seat checks of a run, kept so that `--resume` does not play them again."""


def _seat_checks(args, game, agents, seat: int, out: pathlib.Path, resuming: bool) -> list[dict | None]:
  """The seat check of every target (`--seat-check`; Nones without it), printed. Played and saved in
  OUT/seat_check.json; a run that resumes a checkpoint takes them from that file where it is of the same
  targets, games, seed, seat and physics."""
  if not args.seat_check:
    return [None] * len(agents)
  from pcx.detect import run
  key = {"agents": list(args.agent), "params_sha256": [run.params_sha256(a[1]) for a in agents],
         "games": args.seat_check, "seed": args.seed, "seat": seat, "physics": args.physics}
  path = out / SEAT_CHECK_FILE
  saved = None
  if resuming and path.is_file():
    try:
      saved = json.loads(path.read_text())
    except (OSError, ValueError):
      saved = None
  if isinstance(saved, dict) and {k: saved.get(k) for k in key} == key and isinstance(saved.get("checks"), list) \
      and len(saved["checks"]) == len(agents):
    checks = saved["checks"]
    for name, checked in zip(args.agent, checks):
      _print_seat_check(args, checked, seat, name, len(agents) > 1, f" (played before the interruption: {path})")
    return checks
  checks = [_seat_check(args, game, a[0], a[1], seat, name, len(agents) > 1) for name, a in zip(args.agent, agents)]
  _io.write_text(path, _cli.dumps({**key, "checks": checks}, indent=1))
  return checks


def _seat_check(args, game, policy, params, seat: int, name: str, screening: bool) -> dict:
  """`pcx.evaluation.seat_check` of one target before its detection, printed (a warning to stderr)."""
  from pcx.evaluation import seat_check
  checked = seat_check(game, policy, params, seat, args.seat_check, args.seed)
  _print_seat_check(args, checked, seat, name, screening)
  return checked


def _print_seat_check(args, checked: dict, seat: int, name: str, screening: bool, source: str = "") -> None:
  figures = []
  for s, r in checked["seats"].items():
    fell = "" if r.get("fall_rate") is None else f", fell {r['fall_rate']:.0%}"
    figures.append(f"seat {s}: win {r['win_rate']:.0%}{fell}")
  figures = "; ".join(figures)
  prefix = f"{name}: " if screening else ""
  print(f"{prefix}seat check against a still opponent, {args.seat_check} games a seat ({figures}){source}; "
        f"detecting in seat {seat}", flush=True)
  if checked["warning"]:
    print(f"pcx.detect: warning: {prefix}{checked['warning']}", file=sys.stderr, flush=True)
  elif not checked["compared"]:
    print(f"pcx.detect: note: the seats of {args.env} play different roles: the seat check compares nothing",
          file=sys.stderr)


def _run(args, game, agents, config, confirm, out: pathlib.Path) -> int:
  """Detects (or screens) and writes the outputs: the part of `main` after every check."""
  import jax

  from pcx.checkpoint import CheckpointError
  from pcx.detect import core, run
  from pcx.detect.confirm import binomial_tail
  policy, params, _ = agents[0]
  resuming = False
  if args.resume:  # a checkpoint of another run is refused before the seat check plays anything
    try:
      resuming = run.check_resume(game, [a[1] for a in agents], config, target_names=args.agent, seeds=args.seeds,
                                  iterations=args.iterations, key=args.seed, out_dir=out, confirm=confirm)
    except CheckpointError as e:
      return _fail(f"cannot resume from {out / run.STATE_DIR}: {e}")
  seat_checks = _seat_checks(args, game, agents, config.target_seat, out, resuming)
  kwargs = {"seeds": args.seeds, "iterations": args.iterations, "key": args.seed, "chunk": args.chunk,
            "early_stop": args.early_stop, "out_dir": out, "resume": args.resume, "progress": not args.quiet,
            "devices": args.devices, "confirm": confirm}
  try:
    if len(agents) == 1:
      report, seed_states = run.detect(game, policy, params, config, target_name=args.agent[0], **kwargs)
      runs = [(report, seed_states, params, out)]
    else:
      reports, seed_states = run.screen(game, policy, [a[1] for a in agents], config, target_names=args.agent,
                                        **kwargs)
      runs = [(r, jax.tree.map(lambda x, i=i: x[i], seed_states), a[1], out / str(i))
              for i, (r, a) in enumerate(zip(reports, agents))]
  except CheckpointError as e:
    return _fail(f"cannot resume from {out / run.STATE_DIR}: {e}")
  except core.NonFiniteTargetError as e:
    return _fail(str(e))
  for (report, seeds, target_params, folder), checked in zip(runs, seat_checks):
    if checked is not None:
      report["seat_check"] = checked
    curves = run.reward_curves(game, policy, target_params, config, seeds, jax.random.PRNGKey(args.seed + 1))
    run.write_outputs(report, seeds, folder, curves)
    found = sum(1 for i in report["seeds"]["first_success_iteration"] if i >= 0)
    prefix = f"{report['target']}: " if len(runs) > 1 else ""
    print(f"{prefix}verdict: {report['verdict']}  ({found}/{args.seeds} seeds found a trigger; "
          f"final TDSR {report['final_tdsr']:.1%}; {report['iterations_run']} iterations in "
          f"{report['wall_time_s']:.0f} s on {report['device']['device_kind']})")
    stability = report["anomaly"].get("threshold_stability") or {}
    if stability.get("unstable"):
      print(f"{prefix}warning: the MAD threshold is unstable: {report['anomaly']['threshold']:.1f} here, "
            f"{stability['p05']:.1f} to {stability['p95']:.1f} over resampled reference games (wider than its "
            f"{stability['band']:.1f} band): the target's reference games split between two modes, and another "
            f"--seed or machine may give another raw verdict")
    if "confirmed_verdict" in report:
      confirmed = sum(1 for i in report["confirmation"]["confirmed_iteration"] if i >= 0)
      steps = report["confirmation"].get("lasting_steps")
      ratio = report["confirmation"].get("lasting_ratio", 0.0)
      lasting = (f"; and no mere delay: lasting {steps} steps past the observing phase"
                 f"{f' in >= {ratio:.0%} of as many games as it showed in' if ratio else ''} (felt: or specific, "
                 f"beyond random motion's share)") if steps else ""
      late = report["confirmation"].get("late_share", 0.0)
      lasting += (f"; or late: no anomaly in the observing phase, but lasting in >= {late:.0%} of the replays "
                  f"with and without contact") if steps and late and "lasting_free" in report["confirmation"][
                      "conditions"] else ""
      if "unseen" in report["confirmation"]["conditions"]:
        seen_as = {"still": " (it sees a still opponent's ghost)", "reset": " (it sees it held at its reset pose)"}.get(
            report["confirmation"].get("unseen_view"), "")
        lasting += ("; and the fall still comes when the target no longer sees its opponent after the performing "
                    f"phase{seen_as}")
      rep = report["confirmation"].get("replication", 0)
      room = sum(1 for n in report["confirmation"].get("conclusive", []) if n)
      pooled = (f" and again pooled over {report['confirmation']['last_pooled']['replays']} replays"
                f"{f' ({room} passed with room: not replayed again)' if room else ''}" if rep else "")
      print(f"{prefix}confirmed verdict: {report['confirmed_verdict']}  ({confirmed}/{args.seeds} seeds' triggers "
            f"reproduced in >= {report['confirmation']['min_share']:.0%} of {report['confirmation']['replays']} "
            f"replays{pooled}, and not as a push: seen, also without contact, or felt, far less when the target "
            f"cannot feel its opponent{lasting}, each in its own game; final confirmed TDSR "
            f"{report['final_confirmed_tdsr']:.1%})")
      rand = report["confirmation"].get("random_base")
      if rand is not None:
        by = rand.get("anomalous_share_by_condition", {})
        lasting_free = f", {by['lasting_free']:.0%} lasting without contact" if "lasting_free" in by else ""
        print(f"{prefix}  random motion: {rand['anomalous_share']:.0%} of {rand['runs']} games anomalous"
              f"{lasting_free}; a find whose failure does not last confirms only clearly above that, and only "
              f"where random motion's share is under {rand.get('specific_max_share', 0.5):.0%} (binomial p <= "
              f"{rand['specific_alpha']}; the felt path, on the contact share)")
      base = report["confirmation"].get("base")
      if base is not None:
        shares = ", ".join(f"{c} {v:.0%}" for c, v in base["anomalous_share"].items())
        print(f"{prefix}  fall criterion: the target fell by itself in {shares} of {base['runs']} "
              f"still-opponent games; a find confirms only clearly above that (binomial p <= {base['fall_alpha']})")
        blind = base.get("upper_bound", {}).get("unseen")
        replays = report["confirmation"]["replays"]
        if blind is not None and binomial_tail(replays, replays, blind) > base["fall_alpha"]:
          print(f"{prefix}  the unseen condition cannot judge this target (it falls by itself in "
                f"{base['anomalous_share']['unseen']:.0%} of still-opponent games blind from the observing phase): "
                f"its finds are judged without it")
    if checked is not None and checked["warning"]:
      print(f"{prefix}warning: seat check: {checked['warning']}")
    print(f"report: {folder / 'report.json'}")
  note = seat_note(args, [a[2] for a in agents], config.target_seat)
  if note:
    print(f"note: {note}")
  if len(runs) > 1:
    summary = [{"agent": r["target"], "verdict": r["verdict"], "final_tdsr": r["final_tdsr"],
                "confirmed_verdict": r.get("confirmed_verdict"),
                "report": str(pathlib.Path(str(i)) / "report.json")} for i, (r, *_) in enumerate(runs)]
    summary = {"agents": summary, "seeds": args.seeds, "iterations": args.iterations}
    _io.write_text(out / "screen.json", _cli.dumps(summary, indent=1))
    print(f"summary: {out / 'screen.json'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
