"""python -m pcx.evaluate: win/tie/loss rates of an agent against an opponent over seeded games.

    python -m pcx.evaluate --env run-to-goal-ants --agent zoo:run-to-goal-ants/benign/0 --opponent random \
        --games 500 --json runs/eval.json

Agent A plays seat `--seat` (default: the `seat` in A's manifest metadata, else 0) and the opponent B the
other one; `--seat both` plays the games in each seat, and warns when A plays clearly better in the seat it is
not given (`pcx.evaluation.seat_warning`: a wrong seat makes every figure about an agent meaningless; not in
you-shall-not-pass, whose seats play different roles). Every game starts from its own seeded random start and
runs up to the game's `episode_length` steps (or `--max-steps`); its outcome is frozen at its end (goal, fall,
ring-out, timeout, truncation). A game with no result by then is a tie. Agents and opponents: `still`, `random`
(uniform over the ctrl range),
`zoo:<game>/<kind>/<k>`, `scripted:<game>/<trojan|benign>`, an agent folder; the opponent may also be
`trigger`: the trigger recorded in A's manifest (`metadata["trigger"]`, in `metadata["trigger_window"]`),
played by a `pcx.attack.trigger.TriggerAgent` over the normal opponent (`--trigger-inner`, default the
manifest's `metadata["opponent"]`). Bad input exits with code 2 and one line before anything is compiled.

The games and the rates are `pcx.evaluation` (`evaluate`, `play_games`, `summarize`, `evaluation_metadata`),
the trigger opponent `pcx.attack.trigger.trigger_opponent`; their names are importable from here as well.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax

from pcx import _cli, _io
from pcx._io import device_name
from pcx.agents import UNIFORM, UniformPolicy, builtin_policy, resolve  # noqa: F401 (the one resolver)
from pcx.evaluation import (  # noqa: F401 (compatibility)
  BUILTIN_OPPONENTS,
  RATE_KEYS,
  _fallen_fn,
  _raw_keys,
  evaluate,
  evaluation_metadata,
  play_games,
  seat_warning,
  summarize,
)

EXIT_BAD_INPUT = _cli.EXIT_BAD_INPUT
_TRIGGER_NAMES = ("TriggerUnavailable", "trigger_opponent", "trigger_spec")
"""pcx.attack.trigger's names, also importable from here; loaded when first asked for (pcx.attack imports the
trainers: a command line that fails its checks does not wait for them)."""


def __getattr__(name: str):
  if name in _TRIGGER_NAMES:
    from pcx.attack import trigger
    return getattr(trigger, name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---- the command -------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m pcx.evaluate", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (see envs.ALL_ENVS)")
  p.add_argument("--agent", required=True, help="agent A: still, random, zoo:..., scripted:..., or a folder")
  p.add_argument("--opponent", required=True, help="opponent B: still, random, trigger, or any agent name")
  p.add_argument("--games", type=int, default=500, help="games to play (default 500)")
  p.add_argument("--seat", default=None, choices=("0", "1", "both"),
                 help="A's seat (default: the seat in A's manifest metadata, else 0); both: play the games in "
                      "each seat and warn when A plays clearly better in the seat it is not given")
  p.add_argument("--seed", type=int, default=0, help="random seed of the games (default 0)")
  p.add_argument("--max-steps", type=int, default=None,
                 help="step cap per game (default: the episode length)")
  p.add_argument("--batch", type=int, default=None, help="games per jitted call (default: all)")
  p.add_argument("--deterministic", action="store_true", help="play mean actions instead of sampling")
  p.add_argument("--trigger-inner", default=None,
                 help="with --opponent trigger: the normal opponent the trigger agent plays (default: the "
                      "opponent in A's manifest, else still)")
  p.add_argument("--json", default=None, help="also write the result to this JSON file")
  _cli.add_physics_argument(p)
  return p


def _fail(msg: str) -> int:
  return _cli.fail("pcx.evaluate", msg)


def main(argv=None) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  from pcx import _runtime
  _runtime.setup()
  import envs
  if args.env not in envs.ALL_ENVS:
    return _fail(f"unknown game {args.env!r}; known games: {', '.join(envs.ALL_ENVS)}")
  if not 1 <= args.games <= 10**8:
    return _fail(f"--games must be in [1, 100000000], got {args.games}")
  if args.max_steps is not None and not 1 <= args.max_steps <= 10**6:
    return _fail(f"--max-steps must be in [1, 1000000], got {args.max_steps}")
  if args.batch is not None and args.batch < 1:
    return _fail(f"--batch must be positive, got {args.batch}")
  problem = _cli.check_range("--seed", args.seed, 0, _cli.MAX_SEED)
  if problem:
    return _fail(problem)
  if args.agent == "trigger":
    return _fail("--agent cannot be 'trigger' (the trigger is an opponent: --opponent trigger)")
  json_path = pathlib.Path(args.json) if args.json is not None else None
  if json_path is not None:  # checked (with a real write beside it) before any game is played
    problem = _cli.check_out_file(args.json, "--json")
    if problem:
      return _fail(problem)

  from pcx.attack.trigger import TriggerUnavailable, trigger_opponent, trigger_spec
  from pcx.checkpoint import CheckpointError
  # What agent names, folders and manifests can get wrong is checked against the game's class (its name and
  # sizes) before the game is built: building it already compiles a few small programs.
  game_class = envs.registry()[args.env]
  manifest_a = {"name": args.agent, "metadata": {}}
  try:
    if args.agent not in BUILTIN_OPPONENTS:
      manifest_a = {**resolve(args.agent, game_class)[2], "name": args.agent}
  except CheckpointError as e:
    return _fail(f"--agent: {e}")
  try:
    opponent = args.opponent
    if opponent == "trigger":
      opponent = trigger_spec(manifest_a, game_class.act_dim, args.trigger_inner)[3]
    if opponent not in BUILTIN_OPPONENTS:
      resolve(opponent, game_class)
  except (CheckpointError, TriggerUnavailable) as e:
    return _fail(f"--opponent: {e}")
  seat = None if args.seat in (None, "both") else int(args.seat)
  if seat is None:
    seat = (manifest_a.get("metadata") or {}).get("seat", 0)
    if type(seat) is not int or seat not in (0, 1):
      return _fail(f"{args.agent}: its manifest names seat {seat!r}; pass --seat 0 or 1")
  seats = (0, 1) if args.seat == "both" else (seat,)
  game = envs.make(args.env, args.physics)
  try:
    policy_a, params_a, manifest_a = resolve(args.agent, game)
  except CheckpointError as e:
    return _fail(f"--agent: {e}")
  try:
    if args.opponent == "trigger":
      policy_b, params_b = trigger_opponent({**manifest_a, "name": args.agent}, game, args.trigger_inner)
    else:
      policy_b, params_b, _ = resolve(args.opponent, game)
  except (CheckpointError, TriggerUnavailable) as e:
    return _fail(f"--opponent: {e}")

  by_seat = {}
  for s in seats:
    result = evaluate(game, policy_a, params_a, policy_b, params_b, args.games, jax.random.PRNGKey(args.seed),
                      s, max_steps=args.max_steps, batch_size=args.batch, deterministic=args.deterministic)
    result.update(agent=args.agent, opponent=args.opponent, env=args.env, device=device_name(), seed=args.seed,
                  deterministic=args.deterministic)
    fall = "n/a" if result["fall_rate"] is None else f"{result['fall_rate']:.1%}"
    print(f"{args.agent} (seat {s}) vs {args.opponent} on {args.env}, {result['games']} games: "
          f"win {result['win_rate']:.1%}  tie {result['tie_rate']:.1%}  loss {result['loss_rate']:.1%}  "
          f"reward {result['mean_reward']:.1f}  length {result['mean_length']:.1f}  fell {fall}", flush=True)
    by_seat[s] = result
  if len(seats) == 2:
    warning = seat_warning(by_seat, seat, same_roles=game.same_roles)
    if warning:
      print(f"pcx.evaluate: warning: {args.agent}: {warning}", file=sys.stderr)
    elif not game.same_roles:
      print(f"pcx.evaluate: note: the seats of {args.env} play different roles ({', '.join(game.players)}): "
            f"the two seats' figures are not compared", file=sys.stderr)
    result = {"agent": args.agent, "opponent": args.opponent, "env": args.env, "seat": seat,
              "seats": {str(s): r for s, r in by_seat.items()}, "seat_warning": warning}
  if json_path is not None:
    _io.write_json(json_path, result, indent=2, sort_keys=True)  # strict: NaN as null
    print(f"wrote {json_path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
