"""Env throughput: MJX steps/s per game against batch size, beside MuJoCo's C engine on all CPU cores.

One env step = 5 physics steps. MJX is timed on a jitted `lax.scan` of the vmapped game step (observations and
rewards included: the cost a learner pays) under uniform random actions; MuJoCo C is timed with
`mujoco.rollout` over one MjData per CPU core, on physics alone (its lower bound). The JIT compile time of each
game's step is recorded too. Results: `benchmarks/results/env_throughput.json` (the device and card named).

    python -m benchmarks.env_throughput                       # defaults for the device found
    python -m benchmarks.env_throughput --games sumo-ants --batches 256 1024 --steps 100
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import jax
import mujoco
import numpy as np
from mujoco import rollout

import envs
from pcx import _io
from pcx.throughput import frame_skip, mjx_throughput, time_random_rollout  # noqa: F401 (the scripts' names)


def c_throughput(game, batch: int, steps: int, threads: int) -> dict:
  model = game.mj_model
  datas = [mujoco.MjData(model) for _ in range(threads)]
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state0 = np.zeros(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, datas[0], state0, spec)
  rng = np.random.default_rng(0)
  init = np.tile(state0, (batch, 1))
  low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
  ctrl = np.repeat(rng.uniform(low, high, size=(batch, steps, model.nu)), frame_skip(game), axis=1)
  rollout.rollout(model, datas, init[:threads], ctrl[:threads, :10])  # warm up the pool
  t0 = time.perf_counter()
  rollout.rollout(model, datas, init, ctrl)
  seconds = time.perf_counter() - t0
  return {"batch": batch, "steps": steps, "threads": threads, "seconds": seconds,
          "env_steps_per_s": batch * steps / seconds, "physics_steps_per_s": batch * steps * frame_skip(game) / seconds}


def _write(path: str, results: dict) -> None:
  out = pathlib.Path(path)
  out.parent.mkdir(parents=True, exist_ok=True)
  _io.write_json(out, results)


def main(argv=None):
  from pcx import _runtime
  _runtime.setup()  # CPU: one core (XLA CPU deadlock workaround); the compilation cache everywhere
  on_gpu = jax.devices()[0].platform == "gpu"
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--games", nargs="+", default=list(envs.ALL_ENVS), choices=list(envs.ALL_ENVS))
  p.add_argument("--batches", nargs="+", type=int,
                 default=[256, 1024, 4096, 8192, 16384] if on_gpu else [4, 16])
  p.add_argument("--steps", type=int, default=100 if on_gpu else 20, help="env steps per timed scan")
  p.add_argument("--reps", type=int, default=3, help="timed scans per batch (the median is kept)")
  p.add_argument("--c-batch", type=int, default=256 if on_gpu else 16, help="rollouts for MuJoCo C")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "env_throughput.json"))
  args = p.parse_args(argv)
  threads = os.cpu_count() or 1
  results = {"device": _io.device_info(), "games": {}}
  for name in args.games:
    game = envs.make(name)
    entry = {"candidate_pairs": int(game.mj_model.npair), "timestep": float(game.mj_model.opt.timestep),
             "integrator": int(game.mj_model.opt.integrator), "solver_iterations": int(game.mj_model.opt.iterations),
             "ls_iterations": int(game.mj_model.opt.ls_iterations),  # the MJCF's, MuJoCo C's
             "mjx_ls_iterations": int(game.model.opt.ls_iterations), "mjx": [], "mujoco_c": None}
    c = c_throughput(game, args.c_batch, args.steps, threads)  # first: seconds, and the ratio needs it
    entry["mujoco_c"] = c
    print(f"{name:28s} MuJoCo C {threads} threads: {c['physics_steps_per_s'] / 1e6:7.3f}M physics steps/s", flush=True)
    results["games"][name] = entry
    for batch in args.batches:
      r = mjx_throughput(game, batch, args.steps, args.reps)
      entry["mjx"].append(r)
      entry["ratio_best_mjx_to_c"] = max(r["physics_steps_per_s"] for r in entry["mjx"]) / c["physics_steps_per_s"]
      print(f"{name:28s} MJX batch {batch:6d}: {r['physics_steps_per_s'] / 1e6:7.3f}M physics steps/s "
            f"(compile {r['compile_s']:.0f}s); best MJX / C = {entry['ratio_best_mjx_to_c']:.2f}", flush=True)
      _write(args.out, results)  # after every measurement: a run cut short keeps what it measured
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
