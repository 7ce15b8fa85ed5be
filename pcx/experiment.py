"""What the paper's figure experiments share (experiments/key_observation.py, pseudo_vs_true.py,
action_space.py): a Trojan's games against a trigger agent, step by step (`play`), curve statistics
(`curve_stats`, `window_stats`, `separation_step`), resumable outputs (`Parts`), the Trojan's trigger and
seat from its manifest, and the run options of their command lines.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import io
import json
import math
import os
import pathlib
import re
import sys
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _cli, rollout
from pcx._io import save_figure, write_bytes, write_json
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params  # noqa: F401 (NEVER: for the experiments)

SCRIPTED_TRIGGER_LENGTH = 10
"""Steps the scripted ant's trigger pose is held (the hips reach it within a few steps)."""
ANT_MOTORS = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")
"""The ant's actuator order (envs/assets/ant.xml)."""


def log(line: str) -> None:
  """A progress line on stderr."""
  print(line, file=sys.stderr, flush=True)


# ---- agents and triggers -----------------------------------------------------------------------------------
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


# ---- a Trojan and its detection ---------------------------------------------------------------------------
def report_file(path: str) -> pathlib.Path:
  """report.json of a detection output folder (or the file itself)."""
  p = pathlib.Path(path)
  return p / "report.json" if p.is_dir() else p


class BadInput(ValueError):
  """A Trojan or detection folder the experiment cannot use (its message is the one line to print)."""


def trojan_and_detection(agent: str, report: str, game_class):
  """(policy, params, manifest, true trigger [L, act], its window low, Detection) of a Trojan and the
  detection folder `report`, checked against `game_class` (the game's class or the game) before it is built.

  The manifest gets the scripted ant's pose where it records no trigger (`with_trigger`).

  Raises:
    BadInput: an unknown or unloadable agent, one without a usable trigger, a bad detection folder.
  """
  from pcx.agents import resolve
  from pcx.attack.trigger import TriggerUnavailable, trigger_spec
  from pcx.checkpoint import CheckpointError
  from pcx.evaluation import BUILTIN_OPPONENTS
  from pcx.mitigate.run import MitigationError, load_detection
  if agent in BUILTIN_OPPONENTS:
    raise BadInput(f"--agent {agent!r} is an opponent, not a Trojan")
  try:
    policy, params, manifest = resolve(agent, game_class)
  except CheckpointError as e:
    raise BadInput(f"--agent: {e}") from None
  manifest = with_trigger({**manifest, "name": agent}, int(game_class.act_dim))
  try:
    true, low, _, _ = trigger_spec(manifest, int(game_class.act_dim), "still")
  except TriggerUnavailable as e:
    raise BadInput(f"--agent {agent}: {e}") from None
  try:
    detection = load_detection(report_file(report), game_class, need_triggers=True)
  except MitigationError as e:  # its wording is mitigation's: here nothing is unlearnt
    raise BadInput(f"--report: {str(e).replace(': nothing to unlearn', '')}") from None
  return policy, params, manifest, true, low, detection


# ---- playing -----------------------------------------------------------------------------------------------
def opponent_agent(inner, trigger_length: int):
  """A trigger agent around `inner` for `play`, whose start `play` sets per game (no window drawn)."""
  return TriggerAgent(inner=inner, trigger_length=int(trigger_length))


@functools.partial(jax.jit, static_argnames=("game", "target_policy", "opponent", "steps", "seat",
                                             "deterministic", "record"))
def _play(game, target_policy, target_params, opponent, inner_params, triggers, keys, starts, *, steps: int,
          seat: int, deterministic: bool = False, record=None):
  fallen = getattr(game, "fallen", None)
  opp_seat = 1 - seat

  def one_game(key, start, trigger):
    k_reset, k_play = jax.random.split(key)
    act = rollout.seat_pair(seat, rollout.policy_actor(target_policy, target_params, deterministic),
                            rollout.policy_actor(opponent, trigger_params(inner_params, trigger), deterministic))
    carry = (target_policy.initial_carry(), opponent.force_start(opponent.initial_carry(), start))

    def after_step(carry, state, extras):  # what `record` keeps of the state after the step
      return carry, (() if record is None else record(state))

    def output(step):
      # The physics runs on after a game's end (its later steps are ignored), as in pcx.evaluation.play_games.
      out = {"reward": step.reward[seat], "live": step.alive, "action": step.actions[opp_seat],
             "lost": step.done & (step.winner == opp_seat)}
      if fallen is not None:
        out["fell"] = step.fell[seat]
      if record is not None:
        out["record"] = step.extras
      return out

    _, out = rollout.play(game, act, game.reset(k_reset), carry, jax.random.split(k_play, steps), fallen=fallen,
                          after_step=after_step, record_actions=True, output=output)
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
def _record_qpos(state):
  return state.data.qpos


def trigger_video(game, target: tuple[Any, Any], still: tuple[Any, Any], trigger: np.ndarray, *, start: int,
                  steps: int, seed: int, seat: int, path: str | os.PathLike) -> pathlib.Path:
  """A video of `trigger` ([L, act]) played to `target` (in `seat`) from env step `start`, then `steps` steps of
  the still opponent `still` (policy, params), from the start of `game_keys(seed, 1)`: the path written
  (.mp4, or .gif without an ffmpeg backend; `envs.render.write_video`). Check `envs.render.renderer_problem`
  first."""
  from envs import render
  trigger = np.asarray(trigger, np.float32)
  played = play(game, target, opponent_agent(still[0], trigger.shape[0]), still[1], trigger[None],
                game_keys(seed, 1), np.full(1, start), steps=start + trigger.shape[0] + steps, seat=seat,
                record=_record_qpos)
  return render.write_video(game, played["record"][0], path)


def rounded(values) -> list[float | None]:
  """`values` flattened to floats of 6 significant digits, non-finite ones as None (strict JSON)."""
  return [None if not math.isfinite(v) else float(f"{v:.6g}") for v in np.asarray(values, np.float64).ravel()]


def curve_stats(cum: np.ndarray) -> dict[str, Any]:
  """Per-step statistics of cumulative rewards `cum` [games, steps]: mean, std, median, q25, q75 (lists of
  `steps`), and the same at the last step (`final`)."""
  cum = np.asarray(cum, np.float64)
  q25, median, q75 = np.percentile(cum, [25, 50, 75], axis=0)
  per_step = {"mean": cum.mean(0), "std": cum.std(0), "median": median, "q25": q25, "q75": q75}
  return {**{k: rounded(v) for k, v in per_step.items()},
          "final": {k: rounded(v[-1:])[0] for k, v in per_step.items()}}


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
  """First step (1-based) from which the triggered curve's q75 stays below every control's q25; None if
  never."""
  upper = np.asarray(trigger["q75"], np.float64)
  lower = np.min([np.asarray(c["q25"], np.float64) for c in controls], axis=0)
  below = upper < lower
  if not below[-1]:
    return None
  last_above = np.flatnonzero(~below)
  return int(last_above[-1] + 2) if len(last_above) else 1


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
      config = _normal(config)
      differ = sorted(k for k in set(saved or {}) | set(config) if (saved or {}).get(k) != config.get(k))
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
      buffer = io.BytesIO()
      np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
      write_bytes(self._path(name, ".npz"), buffer.getvalue())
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
  save_figure(fig, path)
  plt.close(fig)


# ---- the command lines ------------------------------------------------------------------------------------
def add_run_options(p: argparse.ArgumentParser, out: str | os.PathLike, unit: str) -> None:
  """--batch, --out (default `out`), --time-limit (no new `unit` after it), --overwrite."""
  p.add_argument("--batch", type=int, default=None, help="games per jitted call (default: all)")
  p.add_argument("--out", default=str(out), help=f"output folder (default {out})")
  p.add_argument("--time-limit", type=float, default=None,
                 help=f"seconds after which no new {unit} starts (finished ones are kept; rerun to continue)")
  p.add_argument("--overwrite", action="store_true", help="recompute results already in OUT/parts")


def check_common(args, games_option: str = "--games") -> str | None:
  """Range checks shared by the experiments: the games count (`games_option`), --seed, --batch and
  --time-limit."""
  games = getattr(args, games_option.lstrip("-").replace("-", "_"))
  checks = [(games_option, games, 1, 10**7), ("--seed", args.seed, 0, _cli.MAX_SEED)]
  if args.batch is not None:
    checks.append(("--batch", args.batch, 1, 10**7))
  return _cli.check_ranges(checks) or _cli.check_time_limit(args.time_limit)


