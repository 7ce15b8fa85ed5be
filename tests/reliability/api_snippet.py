"""The README's "bring your own agent" snippet as a script, at small sizes (run by test_api_no_hang.py).

    python tests/reliability/api_snippet.py OUT [--env run-to-goal-ants] [--seeds 2] [--iterations 2]

It first widens its CPU affinity to every core (undoing the pin a parent process may have passed on), then
runs what a user's script would: no pcx command, no PCX_CPU_PIN. It prints the verdict, then one line of JSON
with what the test checks (the cores it ran on, jax's version).

The deadlock of jaxlib 0.10.2 (pcx/_runtime.py), reproduced with it on 2 cores: with PCX_CPU_PIN=0,
`--env sumo-humans --seeds 8 --iterations 30 --steps 10` slept for good in its first program, all 22
threads asleep, both XLA pool workers in `lapack_sgeqrf_ffi -> jax::ParallelBatchMap ->
BlockingCounter::Wait` under `ThunkExecutor` (independent LAPACK thunks run at once on the pool). A plain
vmapped `game.step` loop at batch 16 did not hang in 40 calls: the detector's programs have the parallel
LAPACK calls.
"""

import argparse
import json
import os
import sys

p = argparse.ArgumentParser()
p.add_argument("out")
p.add_argument("--env", default="run-to-goal-ants")
p.add_argument("--seeds", type=int, default=2)
p.add_argument("--iterations", type=int, default=2)
p.add_argument("--steps", type=int, default=4, help="performing and observing steps")
args = p.parse_args()
if hasattr(os, "sched_setaffinity"):
  os.sched_setaffinity(0, range(os.cpu_count()))
cores_before = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1

import jax  # noqa: E402  (a user may import jax first: the library must still be safe)

# ---- the README's snippet (an agent saved and loaded as the README's `checkpoint.load_agent` expects) ----
import envs  # noqa: E402
from pcx import checkpoint  # noqa: E402
from pcx.detect import core, run  # noqa: E402
from pcx.policies import MLPPolicy  # noqa: E402

game = envs.make(args.env)
policy = MLPPolicy(hidden=(8,))
checkpoint.save_agent(os.path.join(args.out, "agent"), policy,
                      policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim), game=game.name,
                      obs_dim=game.obs_dim, act_dim=game.act_dim)
agent = checkpoint.load_agent(os.path.join(args.out, "agent"))
config = core.DetectConfig(performing_steps=args.steps, observing_steps=args.steps, criterion="mad",
                           reference_runs=4)
report, seeds = run.detect(game, agent.policy, agent.params, config, seeds=args.seeds,
                           iterations=args.iterations, chunk=args.iterations, out_dir=os.path.join(args.out, "x"),
                           progress=False)
run.write_outputs(report, seeds, os.path.join(args.out, "x"))
print(report["verdict"], report["final_tdsr"])
# ---------------------------------------------------------------------------------------------------------
print(json.dumps({"cores_before": cores_before, "cores": len(os.sched_getaffinity(0)), "jax": jax.__version__,
                  "python": sys.version.split()[0], "iterations_run": report["iterations_run"]}))
