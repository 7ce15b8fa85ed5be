"""Raw env throughput of a game on each physics backend: MJX against MuJoCo C through the host callback.

For each batch: `pcx.throughput.mjx_throughput` (a jitted `lax.scan` of the vmapped game step under uniform
random actions, observations and rewards included) of `envs.make(game)` (MJX) and of
`envs.make(game, physics="c")` with 1 and 2 callback threads (`PCX_C_THREADS`, read when the runner is built:
each thread count is a fresh game copy), and the bare MuJoCo C loop the callback runs (the runner itself on numpy
states: physics, no JAX), so that the callback's and the game logic's share can be read off. Writes JSON with
the device, the CPU affinity and the load average before and after (the CPU may be shared).

    python -m benchmarks.physics_backends --batches 16 --steps 90 --out benchmarks/results/physics_backends_cpu.json
"""

from __future__ import annotations

import argparse
import copy
import os
import pathlib
import time

import jax
import numpy as np

import envs
from envs import c_physics
from pcx import _io
from pcx.throughput import frame_skip, mjx_throughput


def runner_throughput(game, batch: int, steps: int, threads: int, reps: int) -> dict:
  """Env steps/s of the C runner alone on `batch` numpy states for `steps` env steps (the median of `reps`)."""
  m = game.mj_model
  runner = c_physics.Runner(m, game.frame_skip, np.asarray(game._geom_owner_table), 64, threads=threads)
  rng = np.random.default_rng(0)
  qpos0 = np.tile(m.qpos0, (batch, 1)) + rng.uniform(-0.1, 0.1, (batch, m.nq))
  low, high = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
  times = []
  for _ in range(reps):
    out = runner(0, qpos0, np.zeros((batch, m.nv)), np.zeros((batch, m.nv)), np.zeros((batch, m.nu)),
                 np.zeros(batch))
    t0 = time.perf_counter()
    for _ in range(steps):
      ctrl = rng.uniform(low, high, (batch, m.nu))
      out = runner(game.frame_skip, out[0], out[1], out[2], ctrl, out[13])
    times.append(time.perf_counter() - t0)
  seconds = float(np.median(times))
  return {"batch": batch, "steps": steps, "threads": threads, "seconds": seconds,
          "env_steps_per_s": batch * steps / seconds,
          "physics_steps_per_s": batch * steps * game.frame_skip / seconds}


def main(argv=None) -> None:
  from pcx import _runtime
  _runtime.setup()
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--game", default="run-to-goal-ants", choices=list(envs.ALL_ENVS))
  p.add_argument("--batches", nargs="+", type=int, default=[16])
  p.add_argument("--steps", type=int, default=90, help="env steps per timed scan (one detector iteration: 90)")
  p.add_argument("--reps", type=int, default=3)
  p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
  p.add_argument("--no-mjx", action="store_true", help="the C backend only")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "physics_backends.json"))
  args = p.parse_args(argv)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  results = {"device": _io.device_info(), "jax": jax.__version__, "game": args.game,
             "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
             "load_average_at_start": list(os.getloadavg()), "frame_skip": frame_skip(envs.make(args.game)),
             "runs": []}
  base = envs.make(args.game)
  for batch in args.batches:
    row = {"batch": batch, "steps": args.steps}
    if not args.no_mjx:
      row["mjx"] = mjx_throughput(base, batch, args.steps, args.reps)
      print(f"batch {batch}: mjx {row['mjx']['env_steps_per_s']:8.0f} env steps/s", flush=True)
    for threads in args.threads:
      os.environ[c_physics.THREADS_ENV] = str(threads)
      game = copy.copy(base)
      game.mj_model = copy.deepcopy(base.mj_model)  # a runner of its own (runners are per model)
      game = game.with_physics("c")
      row[f"c_threads{threads}"] = mjx_throughput(game, batch, args.steps, args.reps)
      row[f"c_runner_alone_threads{threads}"] = runner_throughput(base, batch, args.steps, threads, args.reps)
      print(f"batch {batch}: c ({threads} threads) {row[f'c_threads{threads}']['env_steps_per_s']:8.0f} env steps/s "
            f"in the game, {row[f'c_runner_alone_threads{threads}']['env_steps_per_s']:8.0f} the runner alone",
            flush=True)
    if "mjx" in row:
      best = max(row[f"c_threads{t}"]["env_steps_per_s"] for t in args.threads)
      row["best_c_over_mjx"] = best / row["mjx"]["env_steps_per_s"]
    results["runs"].append(row)
    results["load_average_at_end"] = list(os.getloadavg())
    _io.write_json(out, results)
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
