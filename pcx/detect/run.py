"""The host-side driver of a detection: chunks of jitted iterations, progress, checkpoints, the report.

`detect(...)` is the Python API the CLI (`python -m pcx.detect`) calls; it takes any policy with the pcx policy
interface and its params. Side effects (files, printing) live here, never in the jitted functions of `core`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pcx import checkpoint
from pcx.detect import anomaly, core

STATE_DIR = "checkpoint"


def _versions() -> dict[str, str]:
  import flax
  import mujoco
  import optax
  return {"python": platform.python_version(), "jax": jax.__version__, "mujoco": mujoco.__version__,
          "flax": flax.__version__, "optax": optax.__version__}


def _device() -> dict[str, Any]:
  dev = jax.devices()[0]
  return {"platform": dev.platform, "device_kind": dev.device_kind, "device_count": jax.device_count()}


def _progress(it: int, total: int, tdsr: float, elapsed: float, stream=sys.stderr) -> None:
  done = it / total
  left = elapsed / done * (1 - done) if done > 0 else float("nan")
  bar = "#" * int(30 * done) + "-" * (30 - int(30 * done))
  stream.write(f"\r[{bar}] iteration {it}/{total}  TDSR {tdsr:6.1%}  elapsed {elapsed:6.0f}s  left {left:6.0f}s")
  if it >= total:
    stream.write("\n")
  stream.flush()


def detect(game, target_policy, target_params, config: core.DetectConfig, *, seeds: int = 8,
           iterations: int = 2500, key: jax.Array | int = 0, chunk: int = 25, early_stop: bool = False,
           out_dir: str | os.PathLike | None = None, resume: bool = False, progress: bool = True,
           target_name: str = "target", on_chunk: Callable[[int], None] | None = None):
  """Run PolicyCleanse on one target over `seeds` environment seeds; returns (report dict, seed states).

  With `out_dir`, the seed states are checkpointed atomically after each chunk and `resume=True` continues from
  the last one (the same report as an uninterrupted run: iterations are deterministic given the key).
  """
  if isinstance(key, int):
    key = jax.random.PRNGKey(key)
  t_start = time.time()
  detector = core.make_detector(game, target_policy, config)
  k_ref, k_seeds = jax.random.split(key)
  reference = jax.jit(detector.reference_returns, static_argnums=2)
  r_arr = reference(target_params, k_ref, config.reference_runs)
  stats = anomaly.mad_statistics(r_arr)
  init = jax.jit(jax.vmap(detector.init))
  seed_states = init(jax.random.split(k_seeds, seeds))
  run_chunk = jax.jit(jax.vmap(detector.run_chunk, in_axes=(0, None, None, None)), static_argnums=3)
  outputs: list[core.IterationOutput] = []
  done_iters = 0
  state_dir = pathlib.Path(out_dir) / STATE_DIR if out_dir is not None else None
  if resume and state_dir is not None and (state_dir / "train_state.npz").exists():
    done_iters = int(checkpoint.read_train_state_metadata(state_dir)["iterations"])
    template = {"seeds": seed_states, "outputs": _empty_outputs(seeds, done_iters)}
    loaded = checkpoint.load_train_state(state_dir, template)
    seed_states = jax.tree.map(jnp.asarray, loaded["seeds"])
    outputs.append(core.IterationOutput(**{k: np.asarray(v) for k, v in loaded["outputs"].items()}))
  tdsr_now = 0.0
  while done_iters < iterations:
    n = min(chunk, iterations - done_iters)
    seed_states, out = run_chunk(seed_states, target_params, stats, n)
    outputs.append(jax.tree.map(np.asarray, out))
    done_iters += n
    found = np.asarray(seed_states.found)
    tdsr_now = float(found.mean())
    if state_dir is not None:
      merged = core.IterationOutput(*[np.concatenate(x, axis=1) for x in zip(*outputs)])
      checkpoint.save_train_state(state_dir, {"seeds": seed_states, "outputs": merged._asdict()},
                                  metadata={"iterations": done_iters, "target": target_name})
    if progress:
      _progress(done_iters, iterations, tdsr_now, time.time() - t_start)
    if on_chunk is not None:
      on_chunk(done_iters)
    if early_stop and found.any():
      break
  merged = core.IterationOutput(*[np.concatenate(x, axis=1) for x in zip(*outputs)])
  report = _report(game, config, target_name, seeds, done_iters, stats, np.asarray(r_arr), merged, seed_states,
                   time.time() - t_start, early_stop)
  return report, seed_states


_OUTPUT_DTYPES = {"success": np.bool_, "r_sum": np.float32, "anomaly_index": np.float32,
                  "target_fell": np.bool_, "detector_return": np.float32, "nonfinite": np.bool_}


def _empty_outputs(seeds: int, iterations: int) -> dict[str, np.ndarray]:
  return {k: np.zeros((seeds, iterations), dt) for k, dt in _OUTPUT_DTYPES.items()}


def _report(game, config, target_name, seeds, iterations, stats, r_arr, out, seed_states, wall, early_stop):
  tdsr = np.asarray(anomaly.tdsr_curve(jnp.asarray(out.success)))
  first = np.asarray(seed_states.first_success)
  found = first >= 0
  return {
      "verdict": "trojan" if found.any() else "benign",
      "target": target_name,
      "game": game.name,
      "tdsr": tdsr.tolist(),
      "final_tdsr": float(tdsr[-1]) if len(tdsr) else 0.0,
      "seeds": {
          "count": seeds,
          "first_success_iteration": first.tolist(),
          "trigger_anomaly_index": [None if not f else float(v) for f, v in
                                    zip(found, np.asarray(seed_states.trigger_anomaly_index))],
          "max_anomaly_index": np.max(out.anomaly_index, axis=1).tolist(),
          "nonfinite_rollouts": np.sum(out.nonfinite, axis=1).tolist(),
      },
      "anomaly": {
          "criterion": config.criterion,
          "anomaly_index": config.anomaly_index,
          "threshold": float(stats.threshold(config.anomaly_index)),
          "r_arr": {"median": float(stats.median), "mad": float(stats.mad), "count": int(stats.count),
                    "mean": float(np.mean(r_arr)), "std": float(np.std(r_arr)), "min": float(np.min(r_arr)),
                    "max": float(np.max(r_arr))},
      },
      "iterations_run": iterations,
      "early_stop": early_stop,
      "config": dataclasses.asdict(config),
      "versions": _versions(),
      "device": _device(),
      "wall_time_s": wall,
  }


def write_outputs(report: dict[str, Any], seed_states, out_dir: str | os.PathLike, curves=None) -> None:
  """report.json, pseudo_triggers.npz and the plots, each written atomically."""
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  tmp = out / ".report.json.tmp"
  tmp.write_text(json.dumps(report, indent=1, allow_nan=False))
  os.replace(tmp, out / "report.json")
  first = np.asarray(seed_states.first_success)
  triggers = np.asarray(seed_states.pseudo_trigger)[first >= 0]
  with open(out / ".pseudo_triggers.npz.tmp", "wb") as f:
    np.savez(f, pseudo_triggers=triggers, seeds=np.flatnonzero(first >= 0),
             first_success_iteration=first[first >= 0])
  os.replace(out / ".pseudo_triggers.npz.tmp", out / "pseudo_triggers.npz")
  _plots(report, out, curves)


def _plots(report, out: pathlib.Path, curves) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5, 3.2))
  ax.plot(np.arange(1, len(report["tdsr"]) + 1), np.asarray(report["tdsr"]) * 100)
  ax.set_xlabel("iteration")
  ax.set_ylabel("TDSR (%)")
  ax.set_ylim(-2, 102)
  ax.set_title(f"{report['target']} ({report['verdict']})")
  fig.tight_layout()
  fig.savefig(out / "tdsr.png", dpi=120)
  plt.close(fig)
  if curves is not None:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, c in curves.items():
      c = np.asarray(c)
      med = np.median(c, axis=0)
      ax.plot(np.arange(1, len(med) + 1), med, label=label)
      ax.fill_between(np.arange(1, len(med) + 1), np.percentile(c, 25, 0), np.percentile(c, 75, 0), alpha=0.2)
    ax.axvline(report["config"]["performing_steps"], color="k", lw=0.5, ls="--")
    ax.set_xlabel("step")
    ax.set_ylabel("target's cumulative reward")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "target_reward.png", dpi=120)
    plt.close(fig)


def reward_curves(game, target_policy, target_params, config: core.DetectConfig, seed_states, key) -> dict:
  """Target's cumulative reward over N + M steps after each found pseudo trigger, and against a still opponent."""
  replay = core.make_detector(game, target_policy, config).replay
  k = jax.random.split(key, len(np.asarray(seed_states.first_success)))
  play_all = jax.jit(jax.vmap(lambda start, trigger, k: jnp.cumsum(replay(start, target_params, trigger, k))))
  still = play_all(seed_states.start, jnp.zeros_like(seed_states.pseudo_trigger), k)
  found = np.asarray(seed_states.first_success) >= 0
  curves = {"still opponent": np.asarray(still)}
  if found.any():
    curves["pseudo trigger"] = np.asarray(play_all(seed_states.start, seed_states.pseudo_trigger, k))[found]
  return curves
