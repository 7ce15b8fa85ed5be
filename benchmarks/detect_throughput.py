"""Detector throughput: wall time per iteration and seed-iterations/s against the number of seeds K.

Runs PolicyCleanse iterations (rollout of N + M steps, the MAD / fall judgement, the PPO update) for a target
on one game, timing jitted chunks after compilation, beside the compile time; with `--agents A ...`, A copies
of the target screened at once (`pcx.detect.run.screen`'s program: agents x seeds). Results go to
`benchmarks/results/detect_throughput.json` (device named).

    python -m benchmarks.detect_throughput --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan \
        --seeds 64 256 1024 --iterations 10 --agents 1 16
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np

import envs
from pcx import _cli, _io
from pcx._io import device_info
from pcx.agents import resolve
from pcx.detect import anomaly, core
from pcx.throughput import mjx_throughput


def main(argv=None):
  from pcx import _runtime
  _runtime.setup()  # CPU: one core (XLA CPU deadlock workaround); the compilation cache everywhere
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="run-to-goal-ants")
  p.add_argument("--agent", default="scripted:run-to-goal-ants/trojan",
                 help="any agent name; `random` is a stand-in target for a game with no agent of ours")
  p.add_argument("--seeds", nargs="+", type=int, default=[1, 16, 64, 256, 1024])
  p.add_argument("--iterations", type=int, default=10, help="iterations per timed chunk")
  p.add_argument("--agents", nargs="+", type=int, default=[1], help="targets screened at once")
  p.add_argument("--no-raw", action="store_true",
                 help="skip the raw env throughput at the same batch (agents x seeds games, N + M steps)")
  p.add_argument("--performing-steps", type=int, default=40)
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "detect_throughput.json"))
  _cli.add_physics_argument(p)
  args = p.parse_args(argv)
  game = envs.make(args.env, args.physics)
  policy, params, _ = resolve(args.agent, game)  # `random`/`still` too: a stand-in target
  config = core.DetectConfig(performing_steps=args.performing_steps, reference_runs=500)
  det = core.make_detector(game, policy, config)
  t0 = time.perf_counter()
  r_arr = jax.jit(det.reference_returns, static_argnums=2)(params, jax.random.PRNGKey(0), config.reference_runs)
  stats = jax.block_until_ready(anomaly.mad_statistics(r_arr))
  ref_s = time.perf_counter() - t0
  results = {"device": device_info(), "env": args.env, "physics": args.physics, "agent": args.agent, "config": {
      "performing_steps": config.performing_steps, "observing_steps": config.observing_steps,
      "iterations_per_chunk": args.iterations}, "reference_runs_s_with_compile": ref_s, "runs": []}
  per_seed = jax.vmap(det.run_chunk, in_axes=(0, None, None, None))
  for a in args.agents:
    stacked = jax.tree.map(lambda x, a=a: jax.numpy.stack([jax.numpy.asarray(x)] * a), params)
    a_stats = jax.tree.map(lambda x, a=a: jax.numpy.stack([x] * a), stats)
    run = jax.jit(jax.vmap(per_seed, in_axes=(0, 0, 0, None), axis_size=a), static_argnums=3)
    for k in args.seeds:
      one = jax.vmap(det.init)(jax.random.split(jax.random.PRNGKey(1), k))
      seeds = jax.tree.map(lambda x, a=a: jax.numpy.broadcast_to(x[None], (a,) + x.shape), one)
      t0 = time.perf_counter()
      compiled = run.lower(seeds, stacked, a_stats, args.iterations).compile()
      compile_s = time.perf_counter() - t0
      seeds, out = jax.block_until_ready(compiled(seeds, stacked, a_stats))
      times = []
      for _ in range(2):
        t0 = time.perf_counter()
        seeds, out = jax.block_until_ready(compiled(seeds, stacked, a_stats))
        times.append(time.perf_counter() - t0)
      per_iter = float(np.median(times)) / args.iterations
      steps = config.rollout_steps * config.rollouts_per_iteration
      runs = a * k
      r = {"agents": a, "seeds": k, "seed_runs": runs, "compile_s": compile_s, "seconds_per_iteration": per_iter,
           "seed_iterations_per_s": runs / per_iter, "env_steps_per_s": runs * steps / per_iter,
           "tdsr_after": float(np.asarray(seeds.found).mean())}
      if not args.no_raw:
        raw = mjx_throughput(game, runs, config.rollout_steps, reps=2)
        r["raw_env_steps_per_s"] = raw["env_steps_per_s"]
        r["share_of_raw_env_throughput"] = r["env_steps_per_s"] / raw["env_steps_per_s"]
      results["runs"].append(r)
      print(f"A={a:3d} K={k:5d}: {per_iter * 1e3:8.1f} ms/iteration, {runs / per_iter:9.1f} seed-iterations/s, "
            f"{runs * steps / per_iter / 1e3:8.1f}k env steps/s (compile {compile_s:.0f}s)", flush=True)
      out = pathlib.Path(args.out)
      out.parent.mkdir(parents=True, exist_ok=True)
      _io.write_json(out, results)  # after every K: a run cut short keeps what it measured
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
