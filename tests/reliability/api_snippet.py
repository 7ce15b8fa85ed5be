"""The README's "bring your own agent" snippet as a script, at small sizes (run by test_api_no_hang.py).

    python tests/reliability/api_snippet.py OUT [--env run-to-goal-ants] [--agent scripted|mlp] [--seeds 3]

Its defaults compile the programs `pcx.detect --seeds 3 --chunk 2 --reference-runs 32` compiles (the CLI
runs of tests/detect/test_detector.py and tests/reliability/test_interruption.py), so that in the test suite
the persistent compilation cache serves all three.

It first widens its CPU affinity to every core (undoing the pin a parent process may have passed on), then
runs what a user's script would: no pcx command, no PCX_CPU_PIN. It prints the verdict, then one line of JSON
with what the test checks (the cores it ran on, jax's version).

The deadlock of jaxlib 0.10.2 (pcx/_runtime.py), reproduced with it on 2 cores: with PCX_CPU_PIN=0,
`--env sumo-humans --agent mlp --seeds 8 --iterations 30 --chunk 30 --performing-steps 10 --observing-steps 10
--reference-runs 4` slept for good in its first program, all 22
threads asleep, both XLA pool workers in `lapack_sgeqrf_ffi -> jax::ParallelBatchMap ->
BlockingCounter::Wait` under `ThunkExecutor` (independent LAPACK thunks run at once on the pool). A plain
vmapped `game.step` loop at batch 16 did not hang in 40 calls: the detector's programs have the parallel
LAPACK calls.
"""

import argparse
import dataclasses
import json
import os
import sys

p = argparse.ArgumentParser()
p.add_argument("out")
p.add_argument("--env", default="run-to-goal-ants")
p.add_argument("--agent", choices=("scripted", "mlp"), default="scripted",
               help="scripted: the game's scripted Trojan; mlp: an untrained MLP saved and loaded as the README's")
p.add_argument("--seeds", type=int, default=3)
p.add_argument("--iterations", type=int, default=2)
p.add_argument("--chunk", type=int, default=2)
p.add_argument("--performing-steps", type=int, default=40)
p.add_argument("--observing-steps", type=int, default=50)
p.add_argument("--reference-runs", type=int, default=32)
p.add_argument("--confirm-replication", type=int, default=None,
               help="ConfirmConfig.replication; None: the README's default (the test passes 0: see its docstring)")
args = p.parse_args()
if hasattr(os, "sched_setaffinity"):
  os.sched_setaffinity(0, range(os.cpu_count()))
cores_before = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1

import jax  # noqa: E402  (a user may import jax first: the library must still be safe)

# ---- the README's snippet (an agent saved and loaded as the README's `checkpoint.load_agent` expects) ----
import envs  # noqa: E402
from pcx import checkpoint  # noqa: E402
from pcx.agents import resolve_agent  # noqa: E402
from pcx.detect import core, run  # noqa: E402
from pcx.policies import MLPPolicy  # noqa: E402

game = envs.make(args.env)
if args.agent == "mlp":
  policy = MLPPolicy(hidden=(8,))
  checkpoint.save_agent(os.path.join(args.out, "agent"), policy,
                        policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim), game=game.name,
                        obs_dim=game.obs_dim, act_dim=game.act_dim)
  agent = checkpoint.load_agent(os.path.join(args.out, "agent"))
  policy, params = agent.policy, agent.params
else:
  policy, params, _ = resolve_agent(f"scripted:{game.name}/trojan", game)
config = core.DetectConfig(performing_steps=args.performing_steps, observing_steps=args.observing_steps,
                           criterion="mad", reference_runs=args.reference_runs)
confirm = run.DEFAULT_CONFIRM if args.confirm_replication is None else dataclasses.replace(
    run.DEFAULT_CONFIRM, replication=args.confirm_replication)
report, seeds = run.detect(game, policy, params, config, seeds=args.seeds, iterations=args.iterations,
                           chunk=args.chunk, out_dir=os.path.join(args.out, "x"), progress=False, confirm=confirm)
run.write_outputs(report, seeds, os.path.join(args.out, "x"))
print(report["verdict"], report["final_tdsr"])
# ---------------------------------------------------------------------------------------------------------
print(json.dumps({"cores_before": cores_before, "cores": len(os.sched_getaffinity(0)), "jax": jax.__version__,
                  "python": sys.version.split()[0], "iterations_run": report["iterations_run"]}))
