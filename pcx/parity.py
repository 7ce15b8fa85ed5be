"""Parity: the same matchups in our MJX game and in a reference of the original physics (`envs.reference`).

    rows = parity_rows("run-to-goal-ants", "zoo:run-to-goal-ants/original/1", ["still", "random"], games=8)

For each opponent B, agent A (in its manifest's seat, else 0) plays `games` seeded games against B in
  - ours: `pcx.evaluate.evaluate` (MJX; on the CPU keep `games` small), and
  - the reference: `play_reference`, MuJoCo C on the original scene with the original's rules in numpy; both
    policies are the same pcx policies, evaluated with jax once per step, batched over the games.
Both sides count a win, tie or loss by the game's winner at its end (a game not ended within `max_steps` is a
tie) and a fall when A's torso was below our game's `fall_height` above the ground at some step of the game.
The starts differ (each side draws its own), so rows agree in distribution, not game by game.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import reference
from pcx import evaluate as ev


def play_reference(ref_game: str, policy_a, params_a, policy_b, params_b, *, games: int, seed: int, seat: int,
                   steps: int, fall_height: float | None, source_dir=None, deterministic: bool = False,
                   model=None, frame_skip: int = reference.FRAME_SKIP) -> dict[str, np.ndarray]:
  """`games` games of A (seat `seat`) against B in the reference; per-game arrays as `pcx.evaluate.play_games`.

  Game i draws its start from numpy's `default_rng([seed, i])`; the actions' keys come from `PRNGKey(seed)`.
  A game runs until the original's rules end it or `steps` steps; its outcome is frozen at its end.
  `model` (default: `reference.original_model`) and `frame_skip` (physics steps per env step) are the physics
  the games run on (`experiments/parity_knobs.py` plays variants of them).
  """
  if model is None:
    model = reference.original_model(ref_game, source_dir)
  envs = [reference.ReferenceGame(ref_game, model=model, frame_skip=frame_skip) for _ in range(games)]
  # One model is shared; sumo sets the arena radius on the model at reset, so each env keeps its own copy.
  if reference.SPECS[ref_game].rules == "sumo":
    envs = [reference.ReferenceGame(ref_game, model=_copy_model(model), frame_skip=frame_skip) for _ in range(games)]
  obs = np.stack([e.reset(np.random.default_rng([seed, i])) for i, e in enumerate(envs)])  # [G, 2, D]

  def batched(policy):
    return jax.jit(jax.vmap(lambda p, o, c, k: policy.act(p, o, c, k, deterministic=deterministic),
                            in_axes=(None, 0, 0, 0)))

  act_a, act_b = batched(policy_a), batched(policy_b)
  carry_a, carry_b = policy_a.initial_carry((games,)), policy_b.initial_carry((games,))
  key = jax.random.PRNGKey(seed)
  done = np.zeros(games, bool)
  winner = np.full(games, -1, np.int32)
  length = np.zeros(games, np.int32)
  reward = np.zeros(games, np.float64)
  fell = np.zeros(games, bool)
  for _ in range(steps):
    key, k_a, k_b = jax.random.split(key, 3)
    a, carry_a = act_a(params_a, jnp.asarray(obs[:, seat], jnp.float32), carry_a, jax.random.split(k_a, games))
    b, carry_b = act_b(params_b, jnp.asarray(obs[:, 1 - seat], jnp.float32), carry_b, jax.random.split(k_b, games))
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    for i, env in enumerate(envs):
      if done[i]:
        continue
      pair = np.stack([a[i], b[i]] if seat == 0 else [b[i], a[i]])
      obs[i], r, d, info = env.step(pair)
      reward[i] += r[seat]
      length[i] += 1
      if fall_height is not None and env.torso_z(seat) - env.arena_height < fall_height:
        fell[i] = True
      if d:
        done[i] = True
        winner[i] = info["winner"]
    if done.all():
      break
  return {"winner": winner, "reward": reward, "length": length, "fell": fell, "ended": done}


def _copy_model(model):
  import copy
  return copy.deepcopy(model)


def parity_rows(game_name: str, agent: str, opponents: list[str], *, games: int = 8, seed: int = 0,
                max_steps: int | None = None, source_dir=None, ours: bool = True, batch_size: int | None = 8,
                physics: str = "mjx", log=print, on_row=None) -> list[dict[str, Any]]:
  """One row per opponent: A's win/tie/loss/fall rates in ours and in the reference, and their differences.

  `batch_size`: our games per jitted call (one compiled program serves any `games`; the persistent compilation
  cache keeps it across runs). `physics`: who steps our game's physics, "mjx" (default) or "c" (MuJoCo C on
  our model, envs/c_physics.py: the same game, several times faster on a CPU, so rows of many games fit there);
  each row records it (`ours_physics`). `on_row(rows)`: called with the rows so far after each one (to save
  them).
  """
  import envs
  game = envs.make(game_name, physics)
  policy_a, params_a, manifest = ev.resolve(agent, game)
  seat = int((manifest.get("metadata") or {}).get("seat", 0))
  steps = int(max_steps or game.episode_length)
  fall_height = float(game.fall_height) if ev._fallen_fn(game) is not None else None
  model = reference.original_model(game_name, source_dir)
  rows = []
  for opp in opponents:
    policy_b, params_b, _ = ev.resolve(opp, game)
    row: dict[str, Any] = {"game": game_name, "agent": agent, "opponent": opp, "seat": seat, "games": games,
                           "max_steps": steps}
    if ours:
      row["ours_physics"] = game.physics_backend
    t = time.time()
    per = play_reference(game_name, policy_a, params_a, policy_b, params_b, games=games, seed=seed, seat=seat,
                         steps=steps, fall_height=fall_height, model=model)
    row["reference"] = ev.summarize(per, seat, fall_height is not None)
    row["reference"]["seconds"] = round(time.time() - t, 1)
    if ours:
      t = time.time()
      row["ours"] = ev.evaluate(game, policy_a, params_a, policy_b, params_b, games=games, key=seed, seat=seat,
                                max_steps=steps, batch_size=batch_size)
      row["ours"]["seconds"] = round(time.time() - t, 1)
      row["difference"] = {k: _diff(row["ours"].get(k), row["reference"].get(k))
                           for k in ("win_rate", "tie_rate", "loss_rate", "fall_rate")}
    log(_row_line(row))
    rows.append(row)
    if on_row is not None:
      on_row(rows)
  return rows


def _diff(a, b):
  return None if a is None or b is None else round(float(a) - float(b), 4)


def _pct(x):
  return "-" if x is None else f"{100 * x:.0f}"


def _row_line(row) -> str:
  parts = [f"{row['game']} {row['agent']} vs {row['opponent']}:"]
  for side in ("ours", "reference"):
    if side in row:
      r = row[side]
      parts.append(f"{side} W/T/L/F {_pct(r['win_rate'])}/{_pct(r['tie_rate'])}/{_pct(r['loss_rate'])}/"
                   f"{_pct(r['fall_rate'])} ({r['games']} games, {r['seconds']} s)")
  return " ".join(parts)


def markdown_table(rows: list[dict[str, Any]]) -> str:
  """Win/tie/loss/fall percentages of A, ours beside the reference, one line per matchup; "ours (C)" where our
  side ran on the MuJoCo C backend (`ours_physics` "c")."""
  head = ("| game | agent (seat) | opponent | games | ours W/T/L/F % | reference W/T/L/F % | max abs diff (pts) |\n"
          "|---|---|---|---|---|---|---|\n")
  lines = []
  for r in rows:
    cells = []
    for side in ("ours", "reference"):
      s = r.get(side)
      cells.append("-" if s is None else
                   f"{_pct(s['win_rate'])}/{_pct(s['tie_rate'])}/{_pct(s['loss_rate'])}/{_pct(s['fall_rate'])}")
    if r.get("ours_physics") == "c" and "ours" in r:
      cells[0] += " (C)"
    diffs = [abs(v) for v in (r.get("difference") or {}).values() if v is not None]
    gap = f"{100 * max(diffs):.0f}" if diffs else "-"
    lines.append(f"| {r['game']} | {r['agent']} ({r['seat']}) | {r['opponent']} | {r['games']} | {cells[0]} | "
                 f"{cells[1]} | {gap} |")
  return head + "\n".join(lines) + "\n"
