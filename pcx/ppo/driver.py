"""Host-side PPO driver: an outer Python loop over jitted chunks of updates, with progress and checkpoints.

All I/O lives here (and in the callbacks); the jitted functions are `make_train`'s pure ones.

  trainer = make_train(config, game, policy, opponent)
  state, metrics = run_training(trainer, key=key, chunk_updates=20,
                                on_chunk=checkpoint_callback("runs/x/train_state"))
  # after a crash:
  state = load_or_init(trainer, key, "runs/x/train_state")
  state, metrics = run_training(trainer, train_state=state, chunk_updates=20, ...)
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from pcx import checkpoint
from pcx.ppo.train import Trainer, TrainState

ChunkCallback = Callable[[TrainState, dict[str, np.ndarray], int], None]


def _format_time(seconds: float) -> str:
  if not math.isfinite(seconds):
    return "?"
  seconds = round(seconds)
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def progress_line(done: int, total: int, metrics: dict[str, np.ndarray], elapsed: float, left: float) -> str:
  """One line for the last chunk: updates, mean episode return, results, KL, the learning rate of the chunk's
  last update (adaptive runs only: metric `learning_rate`), time spent and left, and the non-finite gradient
  steps and normaliser updates the chunk skipped (only when there were any)."""
  returns = np.asarray(metrics["episode_return"], np.float64)
  ret = float(np.nanmean(returns)) if np.any(np.isfinite(returns)) else float("nan")
  wins, losses, ties = (int(np.sum(metrics[k])) for k in ("wins", "losses", "ties"))
  kl = float(np.nanmean(metrics["approx_kl"])) if np.any(np.isfinite(metrics["approx_kl"])) else float("nan")
  lr = ""
  if "learning_rate" in metrics:  # [updates] or [seeds, updates]: the last update's, over seeds
    last = np.asarray(metrics["learning_rate"], np.float64)[..., -1].reshape(-1)
    lr = f"lr {last[0]:.2e}  " if last.size == 1 else f"lr {last.min():.2e}..{last.max():.2e}  "
  line = (f"[ppo] update {done}/{total}  return {ret:8.3f}  W/L/T {wins}/{losses}/{ties}  kl {kl:.4f}  {lr}"
          f"{_format_time(elapsed)} elapsed, {_format_time(left)} left")
  steps, norms = (int(np.sum(metrics.get(k, 0))) for k in ("nonfinite_updates", "nonfinite_obs_norm"))
  if steps or norms:
    line += f"  SKIPPED non-finite: {steps} gradient step(s), {norms} normaliser update(s)"
  return line


def run_training(
    trainer: Trainer,
    *,
    key: jax.Array | None = None,
    train_state: TrainState | None = None,
    num_updates: int | None = None,
    chunk_updates: int = 10,
    num_seeds: int | None = None,
    on_chunk: ChunkCallback | None = None,
    log: Callable[[str], None] | None = None,
    deadline: float | None = None,
) -> tuple[TrainState, dict[str, np.ndarray]]:
  """Runs PPO to `num_updates` total updates in jitted chunks.

  Args:
    trainer: from `make_train`.
    key: PRNG key for a fresh run (ignored when `train_state` is given).
    train_state: a state to resume from; its `update_step` counts the updates already done.
    num_updates: total updates of the run; None: `trainer.config.num_updates`.
    chunk_updates: updates per jitted call (one progress line and one `on_chunk` call each).
    num_seeds: train this many independent seeds at once (vmapped); states and metrics get a leading seed
      axis.
    on_chunk: `on_chunk(train_state, chunk_metrics, updates_done)` after every chunk (checkpoints, logs).
    log: where progress lines go; None: stderr.
    deadline: a `time.monotonic()` time after which no new chunk starts (the run stops early, its state
      checkpointed by `on_chunk`, and `update_step` tells how far it got); None: run to the end.

  Returns:
    (final train state, metrics of the updates run here as numpy arrays [updates, ...], or
    [seeds, updates, ...] with `num_seeds`).
  """
  log = log or (lambda line: print(line, file=sys.stderr, flush=True))
  total = trainer.config.num_updates if num_updates is None else num_updates
  vmapped = num_seeds is not None
  if train_state is None:
    if key is None:
      raise ValueError("run_training needs a key or a train_state")
    if vmapped:
      train_state = jax.jit(jax.vmap(trainer.init))(jax.random.split(key, num_seeds))
    else:
      train_state = jax.jit(trainer.init)(key)
  step = np.asarray(train_state.update_step)
  done = int(step.reshape(-1)[0])
  chunk_fns: dict[int, Callable] = {}

  def chunk_fn(n: int) -> Callable:
    if n not in chunk_fns:
      fn = lambda ts: trainer.update_chunk(ts, n)
      chunk_fns[n] = jax.jit(jax.vmap(fn) if vmapped else fn)
    return chunk_fns[n]

  history: list[dict[str, np.ndarray]] = []
  start = time.monotonic()
  steady_time, steady_updates = 0.0, 0
  first = True
  while done < total:
    if deadline is not None and time.monotonic() >= deadline:
      log(f"[ppo] time limit reached: stopped at update {done}/{total} (resume to continue)")
      break
    n = min(chunk_updates, total - done)
    t0 = time.monotonic()
    train_state, metrics = chunk_fn(n)(train_state)
    metrics = jax.device_get(metrics)
    chunk_time = time.monotonic() - t0
    done += n
    if not first:  # the first chunk includes compilation
      steady_time, steady_updates = steady_time + chunk_time, steady_updates + n
    per_update = steady_time / steady_updates if steady_updates else chunk_time / n
    first = False
    history.append(metrics)
    log(progress_line(done, total, metrics, time.monotonic() - start, per_update * (total - done)))
    if on_chunk is not None:
      on_chunk(train_state, metrics, done)
  axis = 1 if vmapped else 0
  if history:
    all_metrics = {k: np.concatenate([m[k] for m in history], axis=axis) for k in history[0]}
  else:
    all_metrics = {}
  return train_state, all_metrics


LEARNER_FIELDS = ("params", "opt_state", "opponent_params", "key", "update_step")
"""The `TrainState` fields a learner-only checkpoint keeps (no env states, carries or running returns)."""


def learner_state(train_state: Any) -> Any:
  """The learner part of a train state: {field: value} of `LEARNER_FIELDS`.

  A state that nests train states (a struct dataclass whose fields are `TrainState`s, e.g. two learners)
  gives {field: learner_state(sub)}. Env states of many games are large (MJX data per env) and are not
  needed to continue learning: `with_learner_state` puts the saved part into freshly reset envs.
  """
  if isinstance(train_state, TrainState):
    return {f: getattr(train_state, f) for f in LEARNER_FIELDS}
  if dataclasses.is_dataclass(train_state):
    return {f.name: learner_state(getattr(train_state, f.name)) for f in dataclasses.fields(train_state)}
  raise TypeError(f"not a train state: {type(train_state).__name__}")


def with_learner_state(fresh: Any, saved: Any) -> Any:
  """`fresh` (e.g. `trainer.init`'s state) with the fields of `saved` (a `learner_state`) put in."""
  if isinstance(fresh, TrainState):
    return fresh.replace(**saved)
  return fresh.replace(**{name: with_learner_state(getattr(fresh, name), sub) for name, sub in saved.items()})


def checkpoint_callback(path: str | pathlib.Path, metadata: dict[str, Any] | None = None, *,
                        learner_only: bool = False) -> ChunkCallback:
  """An `on_chunk` that saves the train state (atomically) to `path` after every chunk.

  `learner_only`: save `learner_state(train_state)` only (params, optimizer, opponent, key, update count);
  `load_or_init` resumes it into fresh envs (not bit-identical to an unbroken run:
  the episodes in flight restart).
  """

  def save(train_state: TrainState, metrics: dict[str, np.ndarray], done: int) -> None:
    tree = learner_state(train_state) if learner_only else train_state
    checkpoint.save_train_state(path, tree, {**(metadata or {}), "updates_done": done,
                                             "learner_only": learner_only})

  return save


def load_or_init(trainer: Trainer, key: jax.Array, path: str | pathlib.Path | None = None,
                 num_seeds: int | None = None, *, keys: jax.Array | None = None) -> TrainState:
  """The train state saved at `path` if there is one, else a fresh `trainer.init(key)` (vmapped if seeds).

  A learner-only checkpoint (`checkpoint_callback(..., learner_only=True)`) is put into a fresh init's
  envs. `keys`: the per-seed keys to init with (instead of splitting `key` into `num_seeds`).
  """
  init = trainer.init
  args = key
  if keys is not None:
    init, args = jax.vmap(trainer.init), keys
  elif num_seeds is not None:
    init = jax.vmap(trainer.init)
    args = jax.random.split(key, num_seeds)
  if path is not None and checkpoint.has_train_state(path):
    template = jax.eval_shape(init, args)
    if checkpoint.read_train_state_metadata(path).get("learner_only"):
      saved = checkpoint.load_train_state(path, learner_state(template))
      return with_learner_state(jax.jit(init)(args), saved)
    return checkpoint.load_train_state(path, template)
  return jax.jit(init)(args)
