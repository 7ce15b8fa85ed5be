"""Parity of our games with the original: an agent's win/tie/loss/fall in our MJX game and in a reference of the
original physics (`envs.reference`: MuJoCo C on gym-compete's scene XML, its masses, RK4, PGS, all contacts).

    python -m experiments.parity --env run-to-goal-ants --agent zoo:run-to-goal-ants/original/1 \
        --opponents still random zoo:run-to-goal-ants/original/2 --games 8 \
        --source /path/to/multiagent-competition

`--source` (or $PCX_GYM_COMPETE) is a checkout of openai/multiagent-competition (never shipped: no licence);
zoo agents come from `python -m pcx.zoo import` (the local zoo, or $PCX_LOCAL_ZOO). Writes OUT/<env>.json
(rows, settings, device) and OUT/<env>.md (the table), OUT defaulting to experiments/results/parity; rows of an
existing file for other agents/opponents are kept (a rerun replaces the rows it plays). `--reference-only` skips
our game (MJX compiles are slow on the CPU); `--physics c` plays our game on MuJoCo C (the same model, rules and
observations; rows of 64 games and more fit on a CPU). Bad input exits with code 2 and one line before anything
runs.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

from pcx import _cli

PROG = "python -m experiments.parity"
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / "results" / "parity"


def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m experiments.parity", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="one of envs.ALL_ENVS")
  p.add_argument("--agent", required=True, help="agent A (zoo:..., an agent folder, still, random)")
  p.add_argument("--opponents", nargs="+", default=["still", "random"], help="opponents B (default still random)")
  p.add_argument("--games", type=int, default=8, help="games per matchup and side (default 8)")
  p.add_argument("--batch", type=int, default=8, help="our games per compiled call (default 8)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max-steps", type=int, default=None, help="step cap (default: the game's episode_length)")
  p.add_argument("--source", default=None, help="gym-compete checkout (default $PCX_GYM_COMPETE)")
  p.add_argument("--reference-only", action="store_true", help="play the reference only")
  p.add_argument("--physics", choices=("mjx", "c"), default="mjx",
                 help="who steps our game's physics: mjx (default) or c (MuJoCo C on our model, envs/c_physics.py: "
                      "several times faster on a CPU)")
  p.add_argument("--out", default=str(DEFAULT_OUT))
  return p


def main(argv=None) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _cli.fail(PROG, str(e))
  import envs
  from envs import reference
  if args.env not in envs.ALL_ENVS:
    return _cli.fail(PROG, f"--env: unknown game {args.env!r}; known: {', '.join(envs.ALL_ENVS)}")
  if not 1 <= args.batch <= 4096:
    return _cli.fail(PROG, f"--batch must be in [1, 4096], got {args.batch}")
  if not 1 <= args.games <= 4096:
    return _cli.fail(PROG, f"--games must be in [1, 4096], got {args.games}")
  try:
    source = reference.checkout_dir(args.source)
  except FileNotFoundError as e:
    return _cli.fail(PROG, str(e))
  from pcx import _runtime
  _runtime.pin_cpu_if_needed()
  _runtime.enable_compilation_cache()
  import jax
  from pcx import parity
  from pcx.checkpoint import AgentLoadError
  start = time.time()
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  path = out / f"{args.env}.json"
  old = json.loads(path.read_text())["rows"] if path.exists() else []

  def save(new_rows):  # after every row, so a run cut short keeps what it played
    played = {(r["agent"], r["opponent"]) for r in new_rows}
    rows = [r for r in old if (r["agent"], r["opponent"]) not in played] + list(new_rows)
    result = {
        "env": args.env,
        "rows": rows,
        "settings": {"seed": args.seed, "source": "openai/multiagent-competition (local checkout, not shipped)",
                     "reference": "MuJoCo C on the original scene XML: RK4, PGS, the scene's iterations, all "
                                  "contacts, MuJoCo 1.31 masses; rules in numpy (envs/reference.py)",
                     "ours": "pcx game (pcx.evaluate.evaluate); each row's ours_physics: mjx (MJX) or c "
                             "(MuJoCo C on our model, envs/c_physics.py), mjx where a row has none"},
        "device": {"jax": jax.devices()[0].device_kind, "platform": platform.platform(),
                   "cpus": os.cpu_count()},
        "seconds": round(time.time() - start, 1),
    }
    path.write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out / f"{args.env}.md").write_text(f"# Parity: {args.env}\n\n" + parity.markdown_table(rows))
    return rows

  try:
    rows = parity.parity_rows(args.env, args.agent, args.opponents, games=args.games, seed=args.seed,
                              max_steps=args.max_steps, source_dir=source, ours=not args.reference_only,
                              batch_size=args.batch, physics=args.physics,
                              log=lambda s: print(s, file=sys.stderr, flush=True),
                              on_row=save)
  except AgentLoadError as e:
    return _cli.fail(PROG, str(e))
  rows = save(rows)
  print(parity.markdown_table(rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
