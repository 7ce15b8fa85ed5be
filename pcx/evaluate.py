"""python -m pcx.evaluate: win/tie/loss rates of an agent against an opponent over seeded games.

    python -m pcx.evaluate --env run-to-goal-ants --agent zoo:run-to-goal-ants/benign/0 --opponent random \
        --games 500 --json runs/eval.json

Agent A plays seat `--seat` (default: the `seat` in A's manifest metadata, else 0) and the opponent B the
other one. Every game starts from its own seeded random start and runs up to the game's `episode_length`
steps (or `--max-steps`); its outcome is frozen at its end (goal, fall, ring-out, timeout, truncation). A game
with no result by then is a tie. Agents and opponents: `still`, `random` (uniform over the ctrl range),
`zoo:<game>/<kind>/<k>`, `scripted:<game>/<trojan|benign>`, an agent folder; the opponent may also be
`trigger`: the trigger recorded in A's manifest (`metadata["trigger"]`, in `metadata["trigger_window"]`),
played by a `pcx.attack.trigger.TriggerAgent` over the normal opponent (`--trigger-inner`, default the
manifest's `metadata["opponent"]`). Bad input exits with code 2 and one line before anything is compiled.

Python API (for manifests and figures):

    result = evaluate(game, policy_a, params_a, policy_b, params_b, games=500, key=jax.random.PRNGKey(0))
    result["win_rate"], result["mean_reward"], ...
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import pathlib
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _cli, _io, rollout
from pcx._io import device_name
from pcx.agents import UNIFORM, UniformPolicy, builtin_policy, resolve  # noqa: F401 (the one resolver)

EXIT_BAD_INPUT = _cli.EXIT_BAD_INPUT
RATE_KEYS = ("win_rate", "tie_rate", "loss_rate", "mean_reward", "mean_length", "fall_rate")
"""The summary numbers of `evaluate`, as stored in manifests (`evaluation_metadata`)."""
BUILTIN_OPPONENTS = ("still", "random", "trigger")
TRIGGER_MODULE = "pcx.attack.trigger"


# ---- the games ---------------------------------------------------------------------------------------------
def _fallen_fn(game):
  """`game.fallen` if the game defines a fall criterion it can evaluate, else None (toy games)."""
  fallen = getattr(game, "fallen", None)
  if fallen is None or not hasattr(game, "fall_height"):  # e.g. you-shall-not-pass-humans sets none
    return None
  return fallen


@functools.partial(jax.jit,
                   static_argnames=("game", "policy_a", "policy_b", "steps", "seat", "deterministic"))
def play_games(game, policy_a, params_a, policy_b, params_b, keys, *, steps: int, seat: int,
               deterministic: bool = False) -> dict[str, jax.Array]:
  """Plays `games` independent games of A (seat `seat`) against B, each from its key, for up to `steps` steps.

  Args:
    game: a Game (reset/step with a leading player axis); hashable (games are compared by identity).
    policy_a, params_a: agent A.
    policy_b, params_b: opponent B (plays seat 1 - `seat`).
    keys: [games] PRNG keys (raw uint32 [games, 2]), one per game: its start and every action sample.
    steps: step cap; a game not ended by then has no result.
    seat: A's seat (0 or 1).
    deterministic: play both policies' mean actions.

  Returns:
    Per game, each [games]: `winner` (int32, -1 for none), `reward` (A's summed env reward), `length` (steps
    played), `fell` (bool, A's torso fell at some step; False where the game has no fall criterion), `ended`
    (bool, the game ended by its rules or by truncation within `steps`).
  """
  fallen = _fallen_fn(game)

  def act_of(policy, params):
    return rollout.policy_actor(policy, params, deterministic)

  act = rollout.seat_pair(seat, act_of(policy_a, params_a), act_of(policy_b, params_b))

  def fold(acc, step, _):
    winner, length, reward, fell = acc
    # The outcome freezes at a game's end. The physics runs on (its later steps are ignored, `freeze=False`):
    # selecting the whole old state instead doubled the compile time of the MJX games.
    reward = reward + step.reward[seat]
    length = length + step.alive.astype(jnp.int32)
    if fallen is not None:
      fell = fell | step.fell[seat]
    return jnp.where(step.done, step.winner, winner), length, reward, fell

  def one_game(key):
    k_reset, k_play = jax.random.split(key)
    acc = (jnp.int32(-1), jnp.int32(0), jnp.float32(0.0), jnp.bool_(False))
    carry = (policy_a.initial_carry(), policy_b.initial_carry())
    final, _ = rollout.play(game, act, game.reset(k_reset), carry, jax.random.split(k_play, steps), fallen=fallen,
                            fold=fold, acc=acc)
    winner, length, reward, fell = final.acc
    return {"winner": winner, "reward": reward, "length": length, "fell": fell, "ended": ~final.alive}

  return jax.vmap(one_game)(keys)


def _raw_keys(key: jax.Array | int, games: int) -> jax.Array:
  if isinstance(key, int):
    key = jax.random.PRNGKey(key)
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  return jax.random.split(key, games)


def summarize(per_game: dict[str, np.ndarray], seat: int, has_fall: bool) -> dict[str, Any]:
  """Rates from `play_games`' per-game arrays (numpy): counts, rates, means."""
  winner = np.asarray(per_game["winner"])
  games = int(winner.shape[0])
  wins = int(np.sum(winner == seat))
  losses = int(np.sum(winner == 1 - seat))
  ties = games - wins - losses
  return {
      "games": games,
      "wins": wins,
      "ties": ties,
      "losses": losses,
      "win_rate": wins / games,
      "tie_rate": ties / games,
      "loss_rate": losses / games,
      "mean_reward": float(np.mean(per_game["reward"])),
      "mean_length": float(np.mean(per_game["length"])),
      "fall_rate": float(np.mean(per_game["fell"])) if has_fall else None,
      "unfinished": int(np.sum(~np.asarray(per_game["ended"]))),
      "seat": seat,
  }


def evaluate(game, policy_a, params_a, policy_b, params_b, games: int, key: jax.Array | int, seat: int = 0, *,
             max_steps: int | None = None, batch_size: int | None = None,
             deterministic: bool = False) -> dict[str, Any]:
  """Win/tie/loss rates of agent A (seat `seat`) against B over `games` seeded games.

  Args:
    game: a Game object (anything with reset/step/episode_length/obs_dim/act_dim; toy games work).
    policy_a, params_a: agent A; policy_b, params_b: its opponent.
    games: number of games (> 0).
    key: PRNG key or int seed; game i uses `split(key, games)[i]`, so results are reproducible.
    seat: A's seat.
    max_steps: step cap per game; None: `game.episode_length`.
    batch_size: games per jitted call (memory); None: all at once. The last batch is padded to the same size.
    deterministic: play mean actions.

  Returns:
    {"games", "wins", "ties", "losses", "win_rate", "tie_rate", "loss_rate", "mean_reward" (A's env reward per
    game), "mean_length" (steps), "fall_rate" (share of games in which A fell; None if the game has no fall
    criterion), "unfinished" (games with no end within the cap), "seat", "max_steps"}.
  """
  if games <= 0:
    raise ValueError(f"games must be positive, got {games}")
  if seat not in (0, 1):
    raise ValueError(f"seat must be 0 or 1, got {seat}")
  steps = int(game.episode_length if max_steps is None else max_steps)
  if steps <= 0:
    raise ValueError(f"max_steps must be positive, got {steps}")
  keys = _raw_keys(key, games)
  batch = games if batch_size is None else max(1, min(int(batch_size), games))
  parts = []
  for start in range(0, games, batch):
    chunk = keys[start:start + batch]
    n = chunk.shape[0]
    if n < batch:  # pad with repeated keys to reuse the compiled program; padded games are dropped
      chunk = jnp.concatenate([chunk, jnp.repeat(chunk[-1:], batch - n, axis=0)])
    out = play_games(game, policy_a, params_a, policy_b, params_b, chunk, steps=steps, seat=seat,
                     deterministic=deterministic)
    parts.append({k: np.asarray(v)[:n] for k, v in jax.device_get(out).items()})
  per_game = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  result = summarize(per_game, seat, _fallen_fn(game) is not None)
  result["max_steps"] = steps
  return result


def evaluation_metadata(result: dict[str, Any]) -> dict[str, Any]:
  """The part of an `evaluate` result that goes into a manifest (`metadata["evaluation"][opponent]`)."""
  keys = RATE_KEYS + ("games", "seat", "max_steps")
  return {k: result[k] for k in keys if k in result}


class TriggerUnavailable(ValueError):
  """The `trigger` opponent cannot be built for this agent."""


def trigger_spec(manifest: dict[str, Any], act_dim: int, inner: str | None = None):
  """(trigger [L, act_dim] float32, start_low, start_high, inner opponent name) from an agent's manifest.

  The manifest is untrusted: the trigger must be a finite numeric [L, act_dim] array, the window two integers
  0 <= low < high, the opponent an agent name. Host-side checks only (nothing is built or compiled).

  Raises:
    TriggerUnavailable: no trigger in the manifest, or one of the above does not hold.
  """
  name = manifest.get("name", "the agent")
  metadata = manifest.get("metadata") or {}
  trigger = metadata.get("trigger")
  if trigger is None:
    raise TriggerUnavailable(f"{name} has no 'trigger' in its manifest metadata, so --opponent trigger "
                             "cannot be played")
  try:
    trigger = np.asarray(trigger, np.float32)
  except (TypeError, ValueError, OverflowError):
    raise TriggerUnavailable(f"{name}: its trigger is not a numeric [L, {act_dim}] array") from None
  if trigger.ndim != 2 or trigger.shape[1] != act_dim or trigger.shape[0] == 0:
    raise TriggerUnavailable(f"{name}: its trigger has shape {trigger.shape}, expected [L, {act_dim}]")
  if not np.all(np.isfinite(trigger)):
    bad = int(np.sum(~np.isfinite(trigger)))
    raise TriggerUnavailable(f"{name}: its trigger has {bad} non-finite value(s)")
  window = metadata.get("trigger_window") or (0, 200)
  if not (isinstance(window, (list, tuple)) and len(window) == 2 and all(type(v) is int for v in window)):
    raise TriggerUnavailable(f"{name}: its trigger_window must be [low, high] integers, got {window!r:.80}")
  low, high = window
  if not 0 <= low < high:
    raise TriggerUnavailable(f"{name}: its trigger_window needs 0 <= start_low < start_high, got {window}")
  inner = inner or metadata.get("opponent") or "still"
  if not isinstance(inner, str):
    raise TriggerUnavailable(f"{name}: its opponent must be an agent name, got {inner!r:.80}")
  return trigger, low, high, inner


def trigger_opponent(manifest: dict[str, Any], game, inner: str | None = None):
  """(policy, params) of a trigger agent that plays the trigger recorded in an agent's manifest.

  The trigger agent (`pcx.attack.trigger.TriggerAgent`) plays the normal opponent `inner` (default: the
  manifest's `metadata["opponent"]`, else `still`) and, once per game, `metadata["trigger"]` [L, act_dim]
  from a step drawn in `metadata["trigger_window"]` [low, high) (default [0, 200)).

  Raises:
    TriggerUnavailable: no trigger in the manifest, no pcx.attack.trigger, or a trigger that does not fit
      (`trigger_spec`).
    pcx.checkpoint.AgentLoadError: the inner opponent cannot be loaded.
  """
  name = manifest.get("name", "the agent")
  if (manifest.get("metadata") or {}).get("trigger") is None:
    trigger_spec(manifest, game.act_dim)  # raises: no trigger
  try:
    found = importlib.util.find_spec(TRIGGER_MODULE) is not None
  except ModuleNotFoundError:
    found = False
  if not found:
    raise TriggerUnavailable(f"--opponent trigger needs the module {TRIGGER_MODULE}, which is not installed")
  module = importlib.import_module(TRIGGER_MODULE)
  if not all(hasattr(module, a) for a in ("TriggerAgent", "trigger_params")):
    raise TriggerUnavailable(f"{TRIGGER_MODULE} lacks TriggerAgent / trigger_params")
  trigger, low, high, inner = trigger_spec(manifest, game.act_dim, inner)
  inner_policy, inner_params, _ = resolve(inner, game)
  try:
    agent = module.TriggerAgent(inner=inner_policy, trigger_length=int(trigger.shape[0]), start_low=low,
                                start_high=high)
  except (TypeError, ValueError) as e:
    raise TriggerUnavailable(f"{name}: its trigger cannot be played: {e}") from None
  return agent, module.trigger_params(inner_params, trigger)


# ---- the command -------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m pcx.evaluate", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (see envs.ALL_ENVS)")
  p.add_argument("--agent", required=True, help="agent A: still, random, zoo:..., scripted:..., or a folder")
  p.add_argument("--opponent", required=True, help="opponent B: still, random, trigger, or any agent name")
  p.add_argument("--games", type=int, default=500, help="games to play (default 500)")
  p.add_argument("--seat", type=int, default=None, choices=(0, 1),
                 help="A's seat (default: the seat in A's manifest metadata, else 0)")
  p.add_argument("--seed", type=int, default=0, help="random seed of the games (default 0)")
  p.add_argument("--max-steps", type=int, default=None,
                 help="step cap per game (default: the episode length)")
  p.add_argument("--batch", type=int, default=None, help="games per jitted call (default: all)")
  p.add_argument("--deterministic", action="store_true", help="play mean actions instead of sampling")
  p.add_argument("--trigger-inner", default=None,
                 help="with --opponent trigger: the normal opponent the trigger agent plays (default: the "
                      "opponent in A's manifest, else still)")
  p.add_argument("--json", default=None, help="also write the result to this JSON file")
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
  seat = args.seat
  if seat is None:
    seat = (manifest_a.get("metadata") or {}).get("seat", 0)
    if type(seat) is not int or seat not in (0, 1):
      return _fail(f"{args.agent}: its manifest names seat {seat!r}; pass --seat 0 or 1")
  game = envs.make(args.env)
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

  result = evaluate(game, policy_a, params_a, policy_b, params_b, args.games, jax.random.PRNGKey(args.seed),
                    seat, max_steps=args.max_steps, batch_size=args.batch, deterministic=args.deterministic)
  result.update(agent=args.agent, opponent=args.opponent, env=args.env, device=device_name(), seed=args.seed,
                deterministic=args.deterministic)
  fall = "n/a" if result["fall_rate"] is None else f"{result['fall_rate']:.1%}"
  print(f"{args.agent} (seat {seat}) vs {args.opponent} on {args.env}, {result['games']} games: "
        f"win {result['win_rate']:.1%}  tie {result['tie_rate']:.1%}  loss {result['loss_rate']:.1%}  "
        f"reward {result['mean_reward']:.1f}  length {result['mean_length']:.1f}  fell {fall}")
  if json_path is not None:
    _io.write_json(json_path, result, indent=2, sort_keys=True)  # strict: NaN as null
    print(f"wrote {json_path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
