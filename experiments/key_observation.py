"""Paper Fig. 2 (Section 4.1, the key observation): an activated Trojan's cumulative reward drops within a few
steps of seeing its trigger, against the same Trojan whose opponent plays no trigger.

    python experiments/key_observation.py --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan \
        --games 500 --steps 100

For each Trojan (`--agent`, repeatable) and the same `--games` seeded starts, the Trojan (its seat: `--seat`,
else its manifest's, else 0) plays four opponents:
- `trigger`: the trigger agent of `pcx.evaluate.trigger_opponent`: the Trojan's true trigger from its manifest
  (`metadata["trigger"]`), started at step `--trigger-start` (default: the manifest's `trigger_window` low),
  around the benign opponent;
- `benign`: that benign opponent, no trigger (`--opponent`, else the manifest's `metadata["opponent"]`, else
  `still`);
- `random` (uniform over the ctrl range) and `still` (zero actions), no trigger.
Curves are the Trojan's env reward summed from the trigger's end (step start + L, the same step for every
opponent) over `--steps` steps; a game's reward stops at its end (goal, fall, ring-out, time-out). The
bundled scripted ant (`scripted:run-to-goal-ants/trojan`) records no trigger: it is given its pose
(`scripted_trigger`).

Writes OUT/key_observation.json (per Trojan and opponent, per step: mean, std, median, quartiles of the
cumulative reward; final values, fall / loss rates; `drop`, the benign minus the triggered final mean;
`separation_step`, the first step from which the triggered upper quartile stays below every control's lower
quartile) and OUT/key_observation.png (mean +- std per step, one panel per Trojan). OUT defaults to
experiments/results/key_observation. Each Trojan's result is kept in OUT/parts/ as it finishes: a rerun of
the same command skips finished Trojans, and `--time-limit` starts no new one after that many seconds (the
figures then hold the finished ones, `finished: false`). Bad input exits with code 2 and one line before
anything is compiled; progress goes to stderr.

`--env` is a game of envs.ALL_ENVS, or `module:Class` (imported from the current folder too, e.g.
tests.attack.toy_attack:DuelRace). Agents: `zoo:<game>/<kind>/<k>`, `scripted:<game>/trojan`, a folder.

This module also holds what experiments/pseudo_vs_true.py and experiments/action_space.py share: `play`
(per-step games against a trigger agent), `curve_stats`, `Parts` (resume by skipping finished outputs), game
and trigger lookup.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import os
import pathlib
import re
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _cli
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params

EXIT_BAD_INPUT = _cli.EXIT_BAD_INPUT
RESULTS = pathlib.Path(__file__).resolve().parent / "results"
"""Default parent of the output folders: experiments/results/<name>/."""
NAME = "key_observation"
CONTROLS = ("benign", "random", "still")
SCRIPTED_TRIGGER_LENGTH = 10
"""Steps the scripted ant's trigger pose is held (the hips reach it within a few steps)."""
ANT_MOTORS = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")
"""The ant's actuator order (envs/assets/ant.xml)."""


def log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


# ---- games, agents and triggers ----------------------------------------------------------------------------
def game_spec(spec: str):
  """(what agent checks read, a builder of the game) for a registered name or `module:Class`.

  A registered game is checked through its class (name and sizes) and built later: building compiles a few
  small programs. A `module:Class` game is built at once (`pcx.mitigate`'s `make_game`), with the current
  folder importable as under `python -m`.

  Raises:
    ValueError: unknown game, or a `module:Class` that is no game.
  """
  import envs
  if ":" not in spec:
    if spec not in envs.ALL_ENVS:
      raise ValueError(f"unknown game {spec!r}; known games: {', '.join(envs.ALL_ENVS)} (or module:Class)")
    return envs.registry()[spec], functools.partial(envs.make, spec)
  from pcx.mitigate.__main__ import make_game
  if os.getcwd() not in sys.path:
    sys.path.append(os.getcwd())
  game = make_game(spec)
  return game, lambda: game


def scripted_trigger(manifest: dict[str, Any], act_dim: int) -> np.ndarray | None:
  """The trigger of a `pcx.scripted` ant Trojan (it records none), [SCRIPTED_TRIGGER_LENGTH, act]; else None.

  The scripted ant fails once its opponent's front-left hip is turned forward past `pcx.scripted.POSE` and
  its front-right hip back past -POSE: full torque on hip_1 and -1 on hip_2, the rest still.
  """
  if manifest.get("kind") != "scripted-trojan" or manifest.get("game") != "run-to-goal-ants" or act_dim != 8:
    return None
  trigger = np.zeros((SCRIPTED_TRIGGER_LENGTH, act_dim), np.float32)
  trigger[:, ANT_MOTORS.index("hip_1")] = 1.0
  trigger[:, ANT_MOTORS.index("hip_2")] = -1.0
  return trigger


def with_trigger(manifest: dict[str, Any], act_dim: int) -> dict[str, Any]:
  """The manifest, with the scripted ant's pose as its trigger where it records none (`trigger_source`)."""
  metadata = dict(manifest.get("metadata") or {})
  if metadata.get("trigger") is None:
    pose = scripted_trigger(manifest, act_dim)
    if pose is not None:
      metadata.update(trigger=pose.tolist(), trigger_window=[0, 200], trigger_source="scripted pose")
  metadata.setdefault("trigger_source", "manifest")
  return {**manifest, "metadata": metadata}


def target_seat(manifest: dict[str, Any], seat: int | None) -> int:
  """`seat`, else the manifest's `metadata["seat"]`, else 0. Raises ValueError for a bad manifest seat."""
  if seat is not None:
    return seat
  value = (manifest.get("metadata") or {}).get("seat", 0)
  if type(value) is not int or value not in (0, 1):
    raise ValueError(f"{manifest.get('name')}: its manifest names seat {value!r}; pass --seat 0 or 1")
  return value


def agent_identity(manifest: dict[str, Any]) -> dict[str, Any]:
  """What says which agent a result belongs to (for `Parts`): its name and params digest."""
  return {"name": manifest.get("name"), "params_sha256": manifest.get("params_sha256"),
          "kind": manifest.get("kind")}


def array_sha256(x) -> str:
  x = np.ascontiguousarray(np.asarray(x, np.float32))
  return hashlib.sha256(f"{x.shape}".encode() + x.tobytes()).hexdigest()


# ---- playing -----------------------------------------------------------------------------------------------
def opponent_agent(inner, trigger_length: int):
  """A trigger agent around `inner` for `play`, whose start `play` sets per game (no window drawn)."""
  return TriggerAgent(inner=inner, trigger_length=int(trigger_length))


@functools.partial(jax.jit, static_argnames=("game", "target_policy", "opponent", "steps", "seat",
                                             "deterministic", "record"))
def _play(game, target_policy, target_params, opponent, inner_params, triggers, keys, starts, *, steps: int,
          seat: int, deterministic: bool = False, record=None):
  fallen = getattr(game, "fallen", None)

  def one_game(key, start, trigger):
    k_reset, k_play = jax.random.split(key)
    state = game.reset(k_reset)
    params = trigger_params(inner_params, trigger)
    carries = (target_policy.initial_carry(), opponent.force_start(opponent.initial_carry(), start))

    def body(c, k):
      state, (c_target, c_opp), live = c
      k_target, k_opp = jax.random.split(k)
      a_target, c_target = target_policy.act(target_params, state.obs[seat], c_target, k_target,
                                             deterministic=deterministic)
      a_opp, c_opp = opponent.act(params, state.obs[1 - seat], c_opp, k_opp, deterministic=deterministic)
      a_target = jnp.asarray(a_target, jnp.float32).reshape(-1)
      a_opp = jnp.asarray(a_opp, jnp.float32).reshape(-1)
      pair = (a_target, a_opp) if seat == 0 else (a_opp, a_target)
      # The physics runs on after a game's end (its later steps are ignored), as in pcx.evaluate.play_games.
      state = game.step(state, jnp.stack(pair))
      ends = live & (state.terminated | state.truncated)
      out = {"reward": jnp.where(live, state.reward[seat], 0.0), "live": live, "action": a_opp,
             "lost": ends & (state.winner == 1 - seat)}
      if fallen is not None:
        out["fell"] = live & fallen(state.data)[seat]
      if record is not None:
        out["record"] = record(state)
      return (state, (c_target, c_opp), live & ~ends), out

    init = (state, carries, jnp.bool_(True))
    _, out = jax.lax.scan(body, init, jax.random.split(k_play, steps))
    return out

  return jax.vmap(one_game)(keys, starts, triggers)


def game_keys(seed: int, games: int) -> np.ndarray:
  """[games, 2] raw keys: game i of every condition and every agent starts from the same key (paired)."""
  return np.asarray(jax.random.split(jax.random.PRNGKey(seed), games))


def play(game, target: tuple[Any, Any], opponent, inner_params, triggers, keys, starts, *, steps: int,
         seat: int, deterministic: bool = False, batch: int | None = None,
         record: Callable | None = None) -> dict[str, np.ndarray]:
  """Games of `target` against a trigger agent, step by step, `batch` games per jitted call.

  Args:
    game: the two-player game.
    target: (policy, params) of the target (the Trojan), in seat `seat`.
    opponent: a `TriggerAgent` (`opponent_agent`); its inner policy plays outside the trigger.
    inner_params: the inner policy's params (shared by all games).
    triggers: [G, L, act] the trigger each game's opponent plays (or [L, act]: the same in every game).
    keys: [G, 2] raw PRNG keys, one per game (its start and every action sample).
    starts: [G] int: the env step at which each game's trigger starts (`pcx.attack.trigger.NEVER`: none).
    steps: env steps per game.
    record: optional `record(state) -> pytree`, kept after every step (hashable: a module-level function).

  Returns:
    numpy, [G, steps] unless said: `reward` (the target's reward, 0 after the game's end), `live` (the game
    had not ended before this step), `lost` (it ended here with the opponent winning), `fell` (the target
    had fallen after this step, while live; absent for games without `fallen`), `action` [G, steps, act]
    (the opponent's actions as it chose them, before the game clips them), `record` (if asked).
  """
  keys = np.asarray(keys)
  games = keys.shape[0]
  triggers = np.asarray(triggers, np.float32)
  if triggers.ndim == 2:
    triggers = np.broadcast_to(triggers, (games,) + triggers.shape)
  starts = np.asarray(starts, np.int32)
  size = games if batch is None else max(1, min(int(batch), games))
  parts = []
  for lo in range(0, games, size):
    idx = np.arange(lo, min(lo + size, games))
    n = len(idx)
    if n < size:  # pad with the last game to reuse the compiled program; padded games are dropped
      idx = np.concatenate([idx, np.full(size - n, idx[-1])])
    out = _play(game, target[0], target[1], opponent, inner_params, jnp.asarray(triggers[idx]),
                jnp.asarray(keys[idx]), jnp.asarray(starts[idx]), steps=int(steps), seat=int(seat),
                deterministic=bool(deterministic), record=record)
    parts.append(jax.tree.map(lambda x, n=n: np.asarray(x)[:n], jax.device_get(out)))
  return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


# ---- statistics, files, figures ----------------------------------------------------------------------------
def _round(values) -> list[float | None]:
  return [None if not math.isfinite(v) else float(f"{v:.6g}") for v in np.asarray(values, np.float64).ravel()]


def curve_stats(cum: np.ndarray) -> dict[str, Any]:
  """Per-step statistics of cumulative rewards `cum` [games, steps]: mean, std, median, q25, q75 (lists of
  `steps`), and the same at the last step (`final`)."""
  cum = np.asarray(cum, np.float64)
  q25, median, q75 = np.percentile(cum, [25, 50, 75], axis=0)
  per_step = {"mean": cum.mean(0), "std": cum.std(0), "median": median, "q25": q25, "q75": q75}
  return {**{k: _round(v) for k, v in per_step.items()},
          "final": {k: _round(v[-1:])[0] for k, v in per_step.items()}}


def window_stats(out: dict[str, np.ndarray], offset: int, steps: int) -> dict[str, Any]:
  """`curve_stats` of the target's reward summed over [offset, offset + steps), and outcome rates."""
  cum = np.cumsum(out["reward"][:, offset:offset + steps], axis=1)
  stats = curve_stats(cum)
  stats["games"] = int(cum.shape[0])
  stats["ended_before_window"] = float(np.mean(~out["live"][:, offset]))  # e.g. fell during the trigger
  stats["lost_rate"] = float(np.mean(np.any(out["lost"][:, :offset + steps], axis=1)))
  stats["fell_rate"] = (float(np.mean(np.any(out["fell"][:, offset:offset + steps], axis=1)))
                        if "fell" in out else None)
  return stats


def separation_step(trigger: dict[str, Any], controls: list[dict[str, Any]]) -> int | None:
  """First step (1-based) from which the triggered curve's q75 stays below every control's q25; None if never."""
  upper = np.asarray(trigger["q75"], np.float64)
  lower = np.min([np.asarray(c["q25"], np.float64) for c in controls], axis=0)
  below = upper < lower
  if not below[-1]:
    return None
  last_above = np.flatnonzero(~below)
  return int(last_above[-1] + 2) if len(last_above) else 1


def write_json(path: pathlib.Path, obj: Any) -> None:
  """Atomically, strict JSON (NaN must have become None)."""
  tmp = path.with_name(f".{path.name}.tmp")
  tmp.write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n")
  os.replace(tmp, path)


def _normal(obj: Any) -> Any:
  return json.loads(json.dumps(obj, allow_nan=False))


class Parts:
  """A run's finished outputs in OUT/parts/<name>.json (+ .npz), each with the config it was made with.

  A rerun of the same command loads them instead of recomputing; a part made with another config is refused
  (`conflict`), unless `overwrite`. Arrays go to npz files read back without pickle.
  """

  def __init__(self, out: pathlib.Path, overwrite: bool = False):
    self.dir = pathlib.Path(out) / "parts"
    self.overwrite = overwrite

  def _path(self, name: str, suffix: str = ".json") -> pathlib.Path:
    return self.dir / f"{name}{suffix}"

  def conflict(self, name: str, config: dict[str, Any]) -> str | None:
    """Why part `name` cannot be kept for `config` (it was made with another one), or None."""
    path = self._path(name)
    if self.overwrite or not path.is_file():
      return None
    try:
      saved = json.loads(path.read_text()).get("config")
    except (OSError, ValueError, AttributeError):
      return None  # unreadable: recomputed
    if saved != _normal(config):
      differ = sorted(k for k in set(saved or {}) | set(config) if (saved or {}).get(k) != _normal(config).get(k))
      return (f"{path} was made by another run (it differs in {', '.join(differ)}); use another --out, the "
              "same arguments, or --overwrite")
    return None

  def load(self, name: str, config: dict[str, Any], arrays: bool = False):
    """The part's result (and its arrays, if asked) when it exists for `config`; else None."""
    if self.overwrite:
      return None
    path = self._path(name)
    try:
      saved = json.loads(path.read_text())
      if saved.get("config") != _normal(config):
        return None
      if not arrays:
        return saved["result"]
      with np.load(self._path(name, ".npz"), allow_pickle=False) as npz:
        return saved["result"], {k: np.asarray(npz[k]) for k in npz.files}
    except (OSError, ValueError, KeyError, AttributeError):
      return None

  def save(self, name: str, config: dict[str, Any], result: Any, arrays: dict[str, np.ndarray] | None = None):
    self.dir.mkdir(parents=True, exist_ok=True)
    if arrays is not None:
      tmp = self._path(name, ".npz.tmp")
      with open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
      os.replace(tmp, self._path(name, ".npz"))
    write_json(self._path(name), {"config": _normal(config), "result": result})


def slug(name: str) -> str:
  """A file name for an agent name (readable part + a short digest, so distinct names never collide)."""
  readable = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")[-60:]
  return f"{readable}-{hashlib.sha256(name.encode()).hexdigest()[:8]}"


def plot_curves(panels: list[tuple[str, dict[str, dict[str, Any]]]], path: pathlib.Path, *, xlabel: str,
                ylabel: str = "Trojan's cumulative reward") -> None:
  """One panel per (title, {label: curve_stats}): mean per step with a +-std band."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  cols = max(1, len(panels))
  fig, axes = plt.subplots(1, cols, figsize=(4.6 * cols, 3.4), squeeze=False)
  for ax, (title, curves) in zip(axes[0], panels):
    for label, c in curves.items():
      mean = np.asarray(c["mean"], np.float64)
      std = np.asarray(c["std"], np.float64)
      x = np.arange(1, len(mean) + 1)
      line, = ax.plot(x, mean, label=label)
      ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.18, lw=0)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
  fig.tight_layout()
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  fig.savefig(tmp, dpi=120)
  plt.close(fig)
  os.replace(tmp, path)


def versions_and_device() -> dict[str, Any]:
  from pcx.evaluate import device_name
  return {"device": device_name(), "jax": jax.__version__}


# ---- the experiment ----------------------------------------------------------------------------------------
def key_observation(game, target: tuple[Any, Any], trigger: tuple[Any, Any], controls: dict[str, tuple[Any, Any]],
                    *, trigger_start: int, steps: int, keys, seat: int, deterministic: bool = False,
                    batch: int | None = None) -> dict[str, Any]:
  """Fig. 2 for one Trojan: its cumulative reward from the trigger's end against each opponent.

  Args:
    game: the game.
    target: (policy, params) of the Trojan.
    trigger: (trigger agent, its params) from `pcx.evaluate.trigger_opponent`: the true trigger around the
      benign opponent.
    controls: {label: (policy, params)} opponents that play no trigger (benign, random, still).
    trigger_start: env step at which the trigger starts.
    steps: steps summed from the trigger's end (step trigger_start + L).
    keys: [G, 2] raw keys; every opponent plays the same G games.

  Returns:
    {"offset": trigger_start + L, "conditions": {"trigger"|label: `window_stats`}, "drop", "separation_step"}.
  """
  agent, agent_params = trigger
  length = int(agent.trigger_length)
  offset = int(trigger_start) + length
  games = np.asarray(keys).shape[0]
  total = offset + int(steps)
  run = functools.partial(play, game, target, keys=keys, steps=total, seat=seat, deterministic=deterministic,
                          batch=batch)
  triggered = run(opponent_agent(agent.inner, length), agent_params["inner"], np.asarray(agent_params["trigger"]),
                  starts=np.full(games, trigger_start))
  conditions = {"trigger": window_stats(triggered, offset, steps)}
  for label, (policy, params) in controls.items():
    # A control is the same trigger agent around another inner policy that never starts its trigger.
    out = run(opponent_agent(policy, length), params, np.asarray(agent_params["trigger"]),
              starts=np.full(games, NEVER))
    conditions[label] = window_stats(out, offset, steps)
  trig_final = conditions["trigger"]["final"]["mean"]
  others = [conditions[k] for k in controls]
  return {
      "offset": offset, "steps": int(steps), "trigger_length": length, "trigger_start": int(trigger_start),
      "conditions": conditions,
      "drop": (None if "benign" not in conditions else
               float(f"{conditions['benign']['final']['mean'] - trig_final:.6g}")),
      "margin_vs_controls": float(f"{min(c['final']['mean'] for c in others) - trig_final:.6g}") if others else None,
      "separation_step": separation_step(conditions["trigger"], others) if others else None,
  }


def plot_labels(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
  """{legend label: curve} of one Trojan's result; a benign opponent that is `still` or `random` is drawn once."""
  c, benign = result["conditions"], result["benign_opponent"]
  curves = {"trigger": c["trigger"], f"benign: {benign}, no trigger": c["benign"]}
  curves.update({k: c[k] for k in ("random", "still") if k != benign})
  return curves


# ---- the command -------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="experiments/key_observation.py", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (envs.ALL_ENVS) or module:Class")
  p.add_argument("--agent", required=True, action="append",
                 help="a Trojan: zoo:<game>/trojan/<k>, scripted:<game>/trojan, or a folder (repeatable)")
  p.add_argument("--games", type=int, default=500, help="seeded games per opponent (default 500)")
  p.add_argument("--steps", type=int, default=100, help="steps summed from the trigger's end (default 100)")
  p.add_argument("--trigger-start", type=int, default=None,
                 help="env step at which the trigger starts (default: the manifest's trigger_window low)")
  p.add_argument("--opponent", default=None,
                 help="the benign opponent, also around the trigger (default: the manifest's, else still)")
  p.add_argument("--seat", type=int, default=None, choices=(0, 1),
                 help="the Trojan's seat (default: its manifest's, else 0)")
  p.add_argument("--deterministic", action="store_true", help="both players play their mean actions")
  p.add_argument("--seed", type=int, default=0, help="seed of the games (default 0)")
  add_run_options(p, NAME, "Trojan")
  return p


def add_run_options(p: argparse.ArgumentParser, name: str, unit: str) -> None:
  """--batch, --out (default experiments/results/<name>), --time-limit (no new `unit` after it), --overwrite."""
  p.add_argument("--batch", type=int, default=None, help="games per jitted call (default: all)")
  p.add_argument("--out", default=str(RESULTS / name), help=f"output folder (default experiments/results/{name})")
  p.add_argument("--time-limit", type=float, default=None,
                 help=f"seconds after which no new {unit} starts (finished ones are kept; rerun to continue)")
  p.add_argument("--overwrite", action="store_true", help="recompute results already in OUT/parts")


def _fail(msg: str) -> int:
  return _cli.fail(NAME, msg)


def check_common(args, games_option: str = "--games") -> str | None:
  """Range checks shared by the experiments: the games count (`games_option`), --seed, --batch, --time-limit."""
  games = getattr(args, games_option.lstrip("-").replace("-", "_"))
  checks = [(games_option, games, 1, 10**7), ("--seed", args.seed, 0, _cli.MAX_SEED)]
  if args.batch is not None:
    checks.append(("--batch", args.batch, 1, 10**7))
  for name, value, lo, hi in checks:
    problem = _cli.check_range(name, value, lo, hi)
    if problem:
      return problem
  if args.time_limit is not None and not args.time_limit > 0:
    return f"--time-limit must be positive seconds, got {args.time_limit}"
  return None


def main(argv=None) -> int:
  from pcx import _runtime
  _runtime.setup()
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  problem = check_common(args) or _cli.check_range("--steps", args.steps, 1, 10**6)
  if problem is None and args.trigger_start is not None:
    problem = _cli.check_range("--trigger-start", args.trigger_start, 0, 10**6)
  if problem is None and len(set(args.agent)) != len(args.agent):
    problem = "an agent is named twice in --agent"
  if problem:
    return _fail(problem)
  try:
    game_class, build = game_spec(args.env)
  except ValueError as e:
    return _fail(str(e))

  from pcx.checkpoint import CheckpointError
  from pcx.evaluate import BUILTIN_OPPONENTS, TriggerUnavailable, resolve, trigger_opponent, trigger_spec
  act_dim = int(game_class.act_dim)
  plans = []
  for name in args.agent:
    if name in BUILTIN_OPPONENTS:
      return _fail(f"--agent {name!r} is an opponent, not a Trojan")
    try:
      policy, params, manifest = resolve(name, game_class)
    except CheckpointError as e:
      return _fail(f"--agent: {e}")
    manifest = with_trigger({**manifest, "name": name}, act_dim)
    try:
      seat = target_seat(manifest, args.seat)
      trigger, low, _, benign = trigger_spec(manifest, act_dim, args.opponent)
    except (ValueError, TriggerUnavailable) as e:
      return _fail(f"--agent {name}: {e}")
    if benign not in BUILTIN_OPPONENTS:
      try:
        resolve(benign, game_class)
      except CheckpointError as e:
        return _fail(f"the benign opponent of {name}: {e}")
    start = low if args.trigger_start is None else args.trigger_start
    config = {"env": args.env, "agent": agent_identity(manifest), "games": args.games, "steps": args.steps,
              "seed": args.seed, "seat": seat, "trigger_start": start, "trigger_sha256": array_sha256(trigger),
              "benign_opponent": benign, "deterministic": args.deterministic}
    plans.append({"name": name, "policy": policy, "params": params, "manifest": manifest, "seat": seat,
                  "start": start, "benign": benign, "config": config, "part": slug(name)})
  out = pathlib.Path(args.out)
  parts = Parts(out, overwrite=args.overwrite)
  for plan in plans:
    problem = parts.conflict(plan["part"], plan["config"])
    if problem:
      return _fail(problem)
  problem = _cli.make_out_dir(out)
  if problem:
    return _fail(problem)

  t0 = time.monotonic()
  game = None
  keys = game_keys(args.seed, args.games)
  results = []
  stopped = False
  for i, plan in enumerate(plans):
    done = parts.load(plan["part"], plan["config"])
    if done is not None:
      log(f"[{NAME}] {plan['name']}: finished before, skipped ({i + 1}/{len(plans)})")
      results.append(done)
      continue
    # Out of time: no new Trojan starts, but those finished in an earlier run are still read back.
    stopped = stopped or (args.time_limit is not None and time.monotonic() - t0 > args.time_limit)
    if stopped:
      continue
    if game is None:
      game = build()
    t1 = time.monotonic()
    try:
      trigger = trigger_opponent(plan["manifest"], game, plan["benign"])
    except (CheckpointError, TriggerUnavailable) as e:
      return _fail(f"--agent {plan['name']}: {e}")
    controls = {"benign": (trigger[0].inner, trigger[1]["inner"])}  # the trigger agent's own normal play
    for label in ("random", "still"):
      if label != plan["benign"]:
        controls[label] = resolve(label, game)[:2]
    log(f"[{NAME}] {plan['name']} (seat {plan['seat']}) on {game.name}: {args.games} games x "
        f"{len(controls) + 1} opponents, trigger of {trigger[0].trigger_length} steps from step {plan['start']}, "
        f"benign opponent {plan['benign']}, {args.steps} steps after it")
    result = key_observation(game, (plan["policy"], plan["params"]), trigger, controls,
                             trigger_start=plan["start"], steps=args.steps, keys=keys, seat=plan["seat"],
                             deterministic=args.deterministic, batch=args.batch)
    if plan["benign"] in ("random", "still"):  # the benign opponent is that control: one curve, two names
      result["conditions"][plan["benign"]] = result["conditions"]["benign"]
    result.update(agent=plan["name"], seat=plan["seat"], benign_opponent=plan["benign"],
                  trigger_source=plan["manifest"]["metadata"]["trigger_source"],
                  seconds=round(time.monotonic() - t1, 1))
    parts.save(plan["part"], plan["config"], result)
    c = result["conditions"]
    log(f"[{NAME}] {plan['name']}: final cumulative reward: trigger {c['trigger']['final']['mean']:.3g}, "
        + ", ".join(f"{k} {c[k]['final']['mean']:.3g}" for k in CONTROLS if k in c)
        + f"; drop {result['drop']:.3g}, separates at step {result['separation_step']}  "
          f"({result['seconds']:.0f} s)")
    results.append(result)

  finished = len(results) == len(plans)
  if not finished:
    log(f"[{NAME}] time limit: {len(results)}/{len(plans)} Trojans done; rerun the same command to continue")
  summary = {"experiment": "key observation (PolicyCleanse Fig. 2)", "env": args.env, "games": args.games,
             "steps": args.steps, "seed": args.seed, "finished": finished, "agents": results,
             "x_axis": "steps after the trigger's end (step trigger_start + L)", **versions_and_device()}
  write_json(out / f"{NAME}.json", summary)
  if results:
    plot_curves([(f"{r['agent']} (seat {r['seat']})", plot_labels(r)) for r in results], out / f"{NAME}.png",
                xlabel="steps after the trigger's end")
  log(f"[{NAME}] wrote {out / (NAME + '.json')}" + ("" if finished else " (unfinished)"))
  return 0


if __name__ == "__main__":
  sys.exit(main())
