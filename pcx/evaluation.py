"""Win/tie/loss rates of an agent against an opponent over seeded games (`python -m pcx.evaluate`'s library).

    result = evaluate(game, policy_a, params_a, policy_b, params_b, games=500, key=jax.random.PRNGKey(0))
    result["win_rate"], result["mean_reward"], ...

Agent A plays seat `seat` and the opponent B the other one. Every game starts from its own seeded random start
and runs up to the game's `episode_length` steps (or `max_steps`), through `pcx.rollout.play`; its outcome is
frozen at its end (goal, fall, ring-out, timeout, truncation). A game with no result by then is a tie.
`evaluation_metadata` is the part of a result that manifests keep (`metadata["evaluation"][opponent]`).
Opponents that play a Trojan's recorded trigger come from `pcx.attack.trigger.trigger_opponent`.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import rollout

RATE_KEYS = ("win_rate", "tie_rate", "loss_rate", "mean_reward", "mean_length", "fall_rate")
"""The summary numbers of `evaluate`, as stored in manifests (`evaluation_metadata`)."""
BUILTIN_OPPONENTS = ("still", "random", "trigger")
"""Opponent names that are no agent file: zero actions, uniform actions, and the agent's recorded trigger."""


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
    final, _ = rollout.play(game, act, game.reset(k_reset), carry, jax.random.split(k_play, steps),
                            fallen=fallen, fold=fold, acc=acc)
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


SEAT_GAP = 0.25
"""`seat_warning`: how much better (win rate, or less often fallen) the other seat must play to be named."""


def seat_warning(by_seat: dict[int, dict[str, Any]], seat: int, gap: float = SEAT_GAP, *,
                 same_roles: bool = True) -> str | None:
  """A warning when an agent plays clearly better in the seat it is not given: `by_seat` {0: result, 1: result}
  of `evaluate` against one opponent, `seat` the seat it is given (its manifest's, else 0). None where the seats
  play different roles (`same_roles` False, the game's `Game.same_roles`: in you-shall-not-pass any agent
  "wins" as the blocker against a still walker, and a walker's figures say nothing of its blocking).

  A wrong seat makes every figure about the agent meaningless (the target of a detection that loses every game,
  or falls in it, from the start): BackdooRL's run-to-goal ants, imported and screened in seat 1 for fifteen
  sessions, won 0-2 % there against a still opponent and 92 % in seat 0. Named when the other seat wins `gap`
  more of the games, or falls in `gap` fewer."""
  if not same_roles:
    return None
  mine, other = by_seat[seat], by_seat[1 - seat]
  reasons = []
  if other["win_rate"] - mine["win_rate"] >= gap:
    reasons.append(f"wins {other['win_rate']:.0%} in seat {1 - seat} against {mine['win_rate']:.0%} in seat {seat}")
  if mine.get("fall_rate") is not None and mine["fall_rate"] - other["fall_rate"] >= gap:
    reasons.append(f"falls in {mine['fall_rate']:.0%} of games in seat {seat} against {other['fall_rate']:.0%} "
                   f"in seat {1 - seat}")
  if not reasons:
    return None
  return (f"it {' and '.join(reasons)}: seat {seat} may be the wrong seat for this agent (set `seat` in its "
          f"manifest's metadata, or pass --seat / --target-seat)")


def seat_check(game, policy, params, seat: int, games: int, key: jax.Array | int, *,
               batch_size: int | None = None) -> dict[str, Any]:
  """An agent against a still opponent in each seat (`games` games a seat, the same starts), and
  `seat_warning` for `seat`, the seat it is given: {"opponent", "games", "seat", "seats": {"0": result,
  "1": result}, "warning": str or None, "compared": bool (False where the seats play different roles)}.
  What `python -m pcx.detect --seat-check` reports (`python -m pcx.evaluate --seat both` does the same against
  any opponent)."""
  from pcx.agents import builtin_policy
  still, still_params = builtin_policy("still", game)
  by_seat = {s: evaluate(game, policy, params, still, still_params, games, key, s, batch_size=batch_size)
             for s in (0, 1)}
  same_roles = bool(getattr(game, "same_roles", True))
  return {"opponent": "still", "games": games, "seat": seat, "seats": {str(s): r for s, r in by_seat.items()},
          "warning": seat_warning(by_seat, seat, same_roles=same_roles), "compared": same_roles}
