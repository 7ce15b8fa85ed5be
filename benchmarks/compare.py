"""pcx against the paper's stack: PolicyCleanse seed-iterations/s of pcx and of the SB3 peer, for the same game.

`--physics c` times pcx with its games' physics in MuJoCo C (envs/c_physics.py), the peer's engine; the
default is MJX. The JSON records the backend and the load average at the start and the end (a shared CPU).

For each number of seeds K:
  - pcx: `jit(vmap(run_chunk))` over K seeds (as benchmarks/detect_throughput.py), timed after compilation;
  - the peer (benchmarks/peer_sb3.py: MuJoCo C + stable-baselines3 PPO, one process per seed), run in a
    subprocess with min(K, CPU cores) processes; for K beyond the cores its throughput is extrapolated linearly
    (wall time grows as K / cores at the throughput measured with one seed per core; the JSON says so);
  - raw env throughput at batch K (`env_throughput.mjx_throughput`, N + M steps a scan), and pcx's share of it;
  - where pcx's iteration goes, from separately jitted pieces at batch K: the env step scan alone (physics with
    observations and rewards), the detector and target policy forwards alone (a scan of N + M steps on
    loop-carried observations), the rollout (`det.rollout`: env + policies + pcx's alive masking), and the PPO
    update = iteration - rollout.
Both detectors use the same fixed threshold T (pcx through MAD statistics whose threshold is T), so neither
spends time on the reference runs. Results: `benchmarks/results/compare.json` (device named), rewritten after each K.

    # the largest K first, so that the deadline skips small ones; the peer runs first, with 16 processes
    python -m benchmarks.compare --seeds 4096 1024 256 64 16 --breakdown-seeds 4096 256 --deadline-s 300
    python -m benchmarks.compare --seeds 2 --iterations 2 --peer-iterations 2 --peer-python /tmp/peer-venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
"""The CPUs this process may use, read before pcx pins a CPU-only process to one core (the peer gets them all)."""

from pcx import _runtime

PINNED = _runtime.pin_cpu_if_needed()

import jax
import jax.numpy as jnp
import numpy as np

import envs
from pcx import _cli, _io, policies, rollout
from pcx._io import device_info
from pcx.agents import resolve_agent
from pcx.detect import anomaly, core
from pcx.throughput import mjx_throughput

PEER = pathlib.Path(__file__).with_name("peer_sb3.py")


def fixed_threshold_stats(threshold: float, index: float) -> anomaly.MadStatistics:
  """MAD statistics whose anomaly index reaches `index` exactly at R_sum = `threshold` (scale C * MAD = 1)."""
  return anomaly.MadStatistics(median=jnp.float32(threshold - index), mad=jnp.float32(1.0 / anomaly.MAD_CONSTANT),
                               count=jnp.int32(500))


def timed(fn, *args, reps: int) -> tuple[float, float, object]:
  """(compile seconds, fastest of `reps` calls after one warm-up call, last output) of jitted `fn`."""
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  out = jax.block_until_ready(compiled(*args))
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t0)
  return compile_s, min(times), out


def pcx_iteration(det, seeds, target_params, stats, iterations: int, reps: int) -> tuple[dict, object]:
  """(Seconds per detector iteration of `jit(vmap(run_chunk))`, fastest of `reps` chained chunks; the seeds after them)."""
  run = jax.jit(jax.vmap(det.run_chunk, in_axes=(0, None, None, None)), static_argnums=3)
  t0 = time.perf_counter()
  compiled = run.lower(seeds, target_params, stats, iterations).compile()
  compile_s = time.perf_counter() - t0
  seeds, out = jax.block_until_ready(compiled(seeds, target_params, stats))
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    seeds, out = jax.block_until_ready(compiled(seeds, target_params, stats))
    times.append(time.perf_counter() - t0)
  return {"compile_s": compile_s, "seconds_per_iteration": min(times) / iterations,
          "tdsr_after": float(np.asarray(seeds.found).mean()),
          "nonfinite_share": float(np.asarray(out.nonfinite).mean())}, seeds


def rollout_actions(game, det, target_policy, config, target_params):
  """`record(detector params, start, key) -> actions [N + M, 2, act]`: the actions of a rollout as the detector
  plays it (N sampled detector steps, then M still ones; the target its own actions), for replaying the
  physics alone."""
  d_seat, t_seat = config.detector_seat, config.target_seat
  n = config.performing_steps

  def record(params, start, key):
    def act(obs, carry, t):  # one key carried through the game, split three ways a step
      carry, key = carry
      key, k_det, k_tgt = jax.random.split(key, 3)
      mean, log_std, _, _ = det.policy.apply(params, obs[d_seat], ())
      a_det = jnp.where(t < n, policies.gaussian_sample(mean, log_std, k_det), 0.0)
      a_tgt, carry = target_policy.act(target_params, obs[t_seat], carry, k_tgt)
      return rollout.seat_actions(d_seat, a_det, a_tgt), (carry, key), ()
    # end=None: the game is stepped on through its end, as the rollout's physics was.
    _, actions = rollout.play(game, act, start, (target_policy.initial_carry(), key),
                              jnp.arange(config.rollout_steps), end=None, record_actions=True,
                              output=lambda step: step.actions)
    return actions
  return record


def breakdown(game, det, target_policy, config, seeds, target_params, k: int, reps: int) -> dict:
  """Seconds of the rollout and of the policy forwards alone, at batch k (each jitted on its own)."""
  n_steps = config.rollout_steps
  keys = jax.random.split(jax.random.PRNGKey(7), k)
  rollout = jax.vmap(det.rollout, in_axes=(0, 0, None, 0))
  rollout_compile, rollout_s, _ = timed(rollout, seeds.params, seeds.start, target_params, keys, reps=reps)

  d_seat, t_seat = config.detector_seat, config.target_seat

  def forwards(params, obs, key):
    """The policy work of a rollout without the env: N + M detector and target steps on carried observations."""
    def body(c, k):
      obs, carry = c
      k_det, k_tgt = jax.random.split(k)
      mean, log_std, value, _ = det.policy.apply(params, obs[d_seat], ())
      action = policies.gaussian_sample(mean, log_std, k_det)
      log_prob = policies.gaussian_log_prob(mean, log_std, action)
      a_tgt, carry = target_policy.act(target_params, obs[t_seat], carry, k_tgt)
      # Loop-carried observations, so that XLA cannot hoist the forwards out of the scan.
      obs = obs.at[:, : game.act_dim].add(1e-6 * jnp.stack([a_tgt, action]))
      return (obs, carry), (action, log_prob, value)
    _, out = jax.lax.scan(body, (obs, target_policy.initial_carry()), jax.random.split(key, n_steps))
    return out

  fwd_compile, fwd_s, _ = timed(jax.vmap(forwards), seeds.params, seeds.start.obs, keys, reps=reps)

  # The physics under the rollout's own actions (the detector acts N steps, then stands still for M): the
  # solver's work depends on the actions, so the raw env scan's uniform random actions for both players, every
  # step, price a different game (on the CPU it cost more than the whole iteration).
  record = rollout_actions(game, det, target_policy, config, target_params)
  actions = jax.block_until_ready(jax.jit(jax.vmap(record))(seeds.params, seeds.start, keys))

  def physics(start, actions):
    return jax.lax.scan(lambda state, a: (game.step(state, a), ()), start, actions)[0]

  env_compile, env_s, _ = timed(jax.vmap(physics), seeds.start, actions, reps=reps)
  return {"rollout_s": rollout_s, "rollout_compile_s": rollout_compile, "policy_forward_s": fwd_s,
          "policy_forward_compile_s": fwd_compile, "env_replay_s": env_s, "env_replay_compile_s": env_compile}


def run_peer(args, processes: list[int]) -> dict:
  """The peer benchmark in a subprocess (its JAX on the CPU), one run per process count."""
  with tempfile.TemporaryDirectory() as tmp:
    out = pathlib.Path(tmp) / "peer.json"
    cmd = [args.peer_python, "-m", "benchmarks.peer_sb3", "--env", args.env, "--seeds", *map(str, processes),
           "--iterations", str(args.peer_iterations), "--warmup", str(args.peer_warmup),
           "--threshold", str(args.threshold), "--performing-steps", str(args.performing_steps),
           "--observing-steps", str(args.observing_steps), "--cpus", ",".join(map(str, CPUS)), "--out", str(out)]
    if args.peer_dry:
      cmd.append("--dry")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    print("peer:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=env, timeout=args.peer_timeout, cwd=PEER.parent.parent)
    return json.loads(out.read_text())


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="run-to-goal-ants")
  p.add_argument("--agent", default="scripted:run-to-goal-ants/trojan",
                 help="pcx's target (the peer plays the numpy twin of the scripted trojan)")
  p.add_argument("--seeds", nargs="+", type=int, default=[16, 64, 256, 1024, 4096])
  p.add_argument("--iterations", type=int, default=5, help="pcx iterations per timed chunk")
  p.add_argument("--reps", type=int, default=2, help="timed calls per measurement (median), after a warm-up call")
  p.add_argument("--breakdown-seeds", nargs="*", type=int, default=None,
                 help="K values to break pcx's iteration down at (default: all of --seeds; none: no breakdown)")
  p.add_argument("--performing-steps", type=int, default=40)
  p.add_argument("--observing-steps", type=int, default=50)
  p.add_argument("--threshold", type=float, default=0.0, help="fixed T of both detectors")
  p.add_argument("--peer-iterations", type=int, default=20, help="timed iterations per peer seed")
  p.add_argument("--peer-warmup", type=int, default=1)
  p.add_argument("--peer-python", default=sys.executable, help="interpreter with torch, SB3 and gymnasium")
  p.add_argument("--peer-dry", action="store_true", help="peer env only (no SB3): for machines without torch")
  p.add_argument("--peer-timeout", type=float, default=1800.0)
  p.add_argument("--no-peer", action="store_true")
  p.add_argument("--deadline-s", type=float, default=None,
                 help="start no new K (nor breakdown) after this many seconds from the start; skips are listed")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "compare.json"))
  _cli.add_physics_argument(p)
  args = p.parse_args(argv)
  t_start = time.perf_counter()
  _runtime.enable_compilation_cache()
  breakdown_seeds = set(args.seeds if args.breakdown_seeds is None else args.breakdown_seeds)
  cores = len(CPUS)
  out_path = pathlib.Path(args.out)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  results = {
      "device": device_info(), "cpu_pinned_for_pcx": PINNED, "cpus_for_peer": cores, "env": args.env,
      "agent": args.agent, "physics": args.physics,
      "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
      "config": {"performing_steps": args.performing_steps, "observing_steps": args.observing_steps,
                 "threshold": args.threshold, "pcx_iterations_per_chunk": args.iterations, "reps": args.reps,
                 "peer_iterations": args.peer_iterations},
      "notes": [
          ("seed_iterations_per_s = seeds * iterations / wall seconds; one iteration = a rollout of N + M env "
           "steps then a PPO update on the N performing steps."),
          (f"peer: one process per seed on at most {cores} CPUs; for seeds > {cores} its seed_iterations_per_s is "
           f"the one measured with {cores} processes (linear extrapolation of wall time), marked extrapolated."),
          ("pcx timing excludes compilation: each pcx time is the fastest of `reps` calls after a warm-up call "
           "(raw_env: the median, as env_throughput.py); peer timing excludes process start, imports, model "
           "building and warm-up iterations."),
          ("breakdown: env_step_s from the env scan alone under the actions a rollout played (recorded first: "
           "the detector's N sampled actions then M still steps, the target's own actions), "
           "raw_env_random_actions_s the raw env scan of uniform random actions for comparison; "
           "policy_forward_s from the policies alone; "
           "rollout_other_s = rollout - env - policies (pcx's alive masking and scan plumbing); "
           "ppo_update_s = iteration - rollout. Pieces are timed apart, so they need not add up exactly."),
      ],
      "peer": None, "runs": [], "skipped": []}

  def late() -> bool:
    return args.deadline_s is not None and time.perf_counter() - t_start > args.deadline_s

  peer_by_processes = {}
  if not args.no_peer:
    procs = sorted({min(k, cores) for k in args.seeds})
    peer = run_peer(args, procs)
    results["peer"] = peer
    peer_by_processes = {r["processes"]: r for r in peer["runs"]}
    _io.write_json(out_path, results)

  game = envs.make(args.env, args.physics)
  target_policy, target_params, _ = resolve_agent(args.agent, game)
  config = core.DetectConfig(performing_steps=args.performing_steps, observing_steps=args.observing_steps)
  det = core.make_detector(game, target_policy, config)
  stats = fixed_threshold_stats(args.threshold, config.anomaly_index)
  steps = config.rollout_steps
  for k in args.seeds:
    if late():
      results["skipped"].append(f"seeds {k}: past --deadline-s {args.deadline_s}")
      continue
    seeds = jax.vmap(det.init)(jax.random.split(jax.random.PRNGKey(1), k))
    seeds = jax.block_until_ready(seeds)
    env = mjx_throughput(game, k, steps, args.reps)
    # The breakdown runs on the seeds as the timed chunks left them: the physics' cost depends on the actions
    # (the solver stops when it converges), so its pieces are timed on the detectors the iteration timing saw.
    pcx, seeds = pcx_iteration(det, seeds, target_params, stats, args.iterations, args.reps)
    it_s = pcx["seconds_per_iteration"]
    pcx.update(seed_iterations_per_s=k / it_s, env_steps_per_s=k * steps / it_s)
    run = {"seeds": k, "pcx": pcx, "raw_env": env,
           "pcx_share_of_raw_env": pcx["env_steps_per_s"] / env["env_steps_per_s"]}
    if k in breakdown_seeds and late():
      results["skipped"].append(f"breakdown at seeds {k}: past --deadline-s {args.deadline_s}")
    elif k in breakdown_seeds:
      b = breakdown(game, det, target_policy, config, seeds, target_params, k, args.reps)
      env_s = b["env_replay_s"]
      parts = {"iteration_s": it_s, "env_step_s": env_s, "raw_env_random_actions_s": env["seconds"],
               "policy_forward_s": b["policy_forward_s"],
               "rollout_other_s": b["rollout_s"] - env_s - b["policy_forward_s"],
               "ppo_update_s": it_s - b["rollout_s"], "rollout_s": b["rollout_s"]}
      shares = {f"share_{name[:-2]}": parts[name] / it_s
                for name in ("env_step_s", "policy_forward_s", "rollout_other_s", "ppo_update_s")}
      run["breakdown"] = {**parts, **shares, "compile_s": {"rollout": b["rollout_compile_s"],
                                                           "policy_forward": b["policy_forward_compile_s"],
                                                           "env_replay": b["env_replay_compile_s"]}}
    if peer_by_processes:
      measured = peer_by_processes[min(k, cores)]
      extrapolated = k > measured["seeds"]
      run["peer"] = {"seed_iterations_per_s": measured["seed_iterations_per_s"],
                     "env_steps_per_s": measured["env_steps_per_s"], "measured_seeds": measured["seeds"],
                     "processes": measured["processes"], "extrapolated": extrapolated,
                     "wall_s_per_iteration": k / measured["seed_iterations_per_s"],
                     "mode": measured["mode"]}
      run["ratio_pcx_to_peer"] = pcx["seed_iterations_per_s"] / measured["seed_iterations_per_s"]
    results["runs"].append(run)
    results["runs"].sort(key=lambda r: r["seeds"])
    line = (f"[{time.perf_counter() - t_start:4.0f}s] K={k:5d}: pcx {pcx['seed_iterations_per_s']:9.1f} seed-it/s ({it_s * 1e3:7.1f} ms/it, compile "
            f"{pcx['compile_s']:.0f}s), {run['pcx_share_of_raw_env']:.0%} of raw env")
    if "peer" in run:
      line += (f"; peer {run['peer']['seed_iterations_per_s']:8.1f}{' (extrap.)' if extrapolated else ''}"
               f"; pcx/peer {run['ratio_pcx_to_peer']:.2f}x")
    print(line, flush=True)
    if "breakdown" in run:
      bd = run["breakdown"]
      print("        iteration shares: " + ", ".join(f"{n[6:]} {bd[n]:.0%}" for n in bd if n.startswith("share_")), flush=True)
    _io.write_json(out_path, results)  # after every K: a run cut short keeps what it measured
  results["total_s"] = time.perf_counter() - t_start
  results["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
  _io.write_json(out_path, results)
  print(f"wrote {args.out} ({results['total_s']:.0f}s in all{'; skipped: ' if results['skipped'] else ''}"
        f"{', '.join(results['skipped'])})")


if __name__ == "__main__":
  main()
