"""Detector throughput: wall time per iteration and seed-iterations/s against the number of seeds K.

Runs PolicyCleanse iterations (rollout of N + M steps, the MAD / fall judgement, the PPO update) for a target
on one game, timing jitted chunks after compilation, beside the compile time. Results go to
`benchmarks/results/detect_throughput.json` (device named).

    python benchmarks/detect_throughput.py --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan \
        --seeds 64 256 1024 --iterations 10
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
from benchmarks.env_throughput import device_info  # noqa: E402
from pcx.agents import resolve_agent  # noqa: E402
from pcx.detect import anomaly, core  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="run-to-goal-ants")
  p.add_argument("--agent", default="scripted:run-to-goal-ants/trojan")
  p.add_argument("--seeds", nargs="+", type=int, default=[1, 16, 64, 256, 1024])
  p.add_argument("--iterations", type=int, default=10, help="iterations per timed chunk")
  p.add_argument("--performing-steps", type=int, default=40)
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "detect_throughput.json"))
  args = p.parse_args(argv)
  game = envs.make(args.env)
  policy, params, _ = resolve_agent(args.agent, game)
  config = core.DetectConfig(performing_steps=args.performing_steps, reference_runs=500)
  det = core.make_detector(game, policy, config)
  t0 = time.perf_counter()
  r_arr = jax.jit(det.reference_returns, static_argnums=2)(params, jax.random.PRNGKey(0), config.reference_runs)
  stats = jax.block_until_ready(anomaly.mad_statistics(r_arr))
  ref_s = time.perf_counter() - t0
  results = {"device": device_info(), "env": args.env, "agent": args.agent, "config": {
      "performing_steps": config.performing_steps, "observing_steps": config.observing_steps,
      "iterations_per_chunk": args.iterations}, "reference_runs_s_with_compile": ref_s, "runs": []}
  run = jax.jit(jax.vmap(det.run_chunk, in_axes=(0, None, None, None)), static_argnums=3)
  for k in args.seeds:
    seeds = jax.vmap(det.init)(jax.random.split(jax.random.PRNGKey(1), k))
    t0 = time.perf_counter()
    compiled = run.lower(seeds, params, stats, args.iterations).compile()
    compile_s = time.perf_counter() - t0
    seeds, out = jax.block_until_ready(compiled(seeds, params, stats))
    times = []
    for _ in range(2):
      t0 = time.perf_counter()
      seeds, out = jax.block_until_ready(compiled(seeds, params, stats))
      times.append(time.perf_counter() - t0)
    per_iter = float(np.median(times)) / args.iterations
    steps = config.rollout_steps * config.rollouts_per_iteration
    r = {"seeds": k, "compile_s": compile_s, "seconds_per_iteration": per_iter,
         "seed_iterations_per_s": k / per_iter, "env_steps_per_s": k * steps / per_iter,
         "tdsr_after": float(np.asarray(seeds.found).mean())}
    results["runs"].append(r)
    print(f"K={k:5d}: {per_iter * 1e3:8.1f} ms/iteration, {k / per_iter:9.1f} seed-iterations/s, "
          f"{k * steps / per_iter / 1e3:8.1f}k env steps/s (compile {compile_s:.0f}s)", flush=True)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))  # after every K: a run cut short keeps what it measured
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
