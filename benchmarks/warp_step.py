"""MJX's two GPU implementations of a game's physics, side by side: JAX (what the games ship) and Warp.

MJX 3.17 steps a model either in JAX (`mjx.put_model(m)`, the games' `envs.base.put_mjx_model`) or through
MuJoCo Warp's own CUDA kernels (`mjx.put_model(m, impl="warp")`, needs the `warp-lang` package MJX pins,
1.18.0). The JAX solver runs its Newton and line-search loops at fixed length under `vmap` (every game pays
for every iteration); Warp's stop per world at the solver's tolerance and launch as CUDA graphs, which is
where the latency of small batches could go (issue 20).

For each game and batch this times `frame_skip` physics steps an env step (`mjx.step` in a `fori_loop`, ctrl
held, uniform random actions; no observation, reward or contact forces: physics only, the same loop in both
implementations) as a jitted `lax.scan`, median of `--reps` after a warm-up, and records compile time and the
share of worlds non-finite at the end. Warp needs its contact and constraint buffers sized up front:
`naconmax` (all worlds) and `njmax` (per world) come from MuJoCo C rollouts of the game's own starts under
random actions (`--headroom` times the largest count seen).

Fidelity (`--fidelity-batch`): from the same states (MuJoCo C rollouts of the game under random actions, so
that bodies are in contact), one env step in each implementation against MuJoCo C's; the qvel error after it
(median, 99th percentile and max over worlds of max |dqvel| / (1 + max |qvel|)), and Warp's against JAX's. The
games' JAX physics is the yardstick: a Warp step that departs from C much further than it does is no candidate.

    python -m benchmarks.warp_step --games run-to-goal-ants --batches 64 4096 --steps 20
Results: JSON with the device named (`--out`). Needs `warp-lang` (not a project dependency).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from pcx import _io
from pcx.throughput import frame_skip

with contextlib.redirect_stdout(io.StringIO()):  # mujoco-mjx prints "Failed to import warp" without it
  from mujoco import mjx


def warp_installed() -> bool:
  from mujoco.mjx import warp as mjxw
  return bool(mjxw.WARP_INSTALLED)


def c_states(game, n: int, env_steps: int, seed: int = 0):
  """`n` (qpos, qvel, ctrl) of the game from its own starts after `env_steps` env steps of uniform random
  actions in MuJoCo C (ctrl: the next step's), and the largest ncon / nefc seen on the way."""
  m = game.mj_model
  starts = jax.jit(jax.vmap(game.reset))(jax.random.split(jax.random.PRNGKey(seed), n))
  qpos0, qvel0 = np.asarray(starts.data.qpos, np.float64), np.asarray(starts.data.qvel, np.float64)
  rng = np.random.default_rng(seed)
  low, high = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
  d = mujoco.MjData(m)
  qpos, qvel, ctrl = [], [], []
  max_con = max_efc = 0
  for i in range(n):
    mujoco.mj_resetData(m, d)
    d.qpos[:], d.qvel[:] = qpos0[i], qvel0[i]
    for _ in range(env_steps):
      d.ctrl[:] = rng.uniform(low, high)
      for _ in range(frame_skip(game)):
        mujoco.mj_step(m, d)
        max_con, max_efc = max(max_con, d.ncon), max(max_efc, d.nefc)
    qpos.append(d.qpos.copy())
    qvel.append(d.qvel.copy())
    ctrl.append(rng.uniform(low, high))
  return np.array(qpos), np.array(qvel), np.array(ctrl), max_con, max_efc


def c_step(game, qpos, qvel, ctrl):
  """qvel after one env step in MuJoCo C from each (qpos, qvel, ctrl)."""
  m = game.mj_model
  d = mujoco.MjData(m)
  out = []
  for q, v, u in zip(qpos, qvel, ctrl):
    mujoco.mj_resetData(m, d)
    d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, u
    for _ in range(frame_skip(game)):
      mujoco.mj_step(m, d)
    out.append(d.qvel.copy())
  return np.array(out)


def models(game, impl: str, batch: int, max_con: int, max_efc: int, headroom: float, rne: bool = False):
  """(mjx Model, a batch of Data at qpos0) for `impl`."""
  m = game.mj_model
  if impl == "jax":
    model = game.model  # the games' MJX settings (line search 4)
    template = mjx.make_data(model)
  else:
    model = mjx.put_model(m, impl="warp")
    # MuJoCo Warp's own options: no overflow prints (the warnings of session 27's H200 run were on), and
    # `cfrc_ext` filled inside the step when asked (`--warp-rne`; the games' observation reads it).
    model = model.tree_replace({"opt._impl.warn_overflow": 0, "opt._impl.run_rne_postconstraint": rne})
    template = mjx.make_data(m, impl="warp", naconmax=int(batch * max(8, headroom * max_con)),
                             njmax=int(max(16, headroom * max_efc)))
  return model, template


def batched_data(model, template, qpos, qvel, ctrl):
  def one(q, v, u):
    return mjx.forward(model, template.replace(qpos=q, qvel=v, ctrl=u))
  return jax.jit(jax.vmap(one))(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32),
                                jnp.asarray(ctrl, jnp.float32))


def physics_loop(model, skip: int):
  step = jax.vmap(mjx.step, in_axes=(None, 0))
  return lambda d: jax.lax.fori_loop(0, skip, lambda _, x: step(model, x), d)


def time_impl(game, impl, batch, steps, reps, max_con, max_efc, headroom, qpos, qvel, rne=False):
  m = game.mj_model
  model, template = models(game, impl, batch, max_con, max_efc, headroom, rne)
  idx = np.arange(batch) % len(qpos)
  data = batched_data(model, template, qpos[idx], qvel[idx], np.zeros((batch, m.nu)))
  low, high = jnp.asarray(m.actuator_ctrlrange[:, 0]), jnp.asarray(m.actuator_ctrlrange[:, 1])
  physics = physics_loop(model, frame_skip(game))

  def run(d, key):
    def body(d, k):
      u = jax.random.uniform(k, (batch, m.nu), minval=low, maxval=high)
      return physics(d.replace(ctrl=u)), ()
    d, _ = jax.lax.scan(body, d, jax.random.split(key, steps))
    return d

  t0 = time.perf_counter()
  compiled = jax.jit(run).lower(data, jax.random.PRNGKey(1)).compile()
  compile_s = time.perf_counter() - t0
  data = jax.block_until_ready(compiled(data, jax.random.PRNGKey(2)))
  times = []
  for rep in range(reps):
    t0 = time.perf_counter()
    data = jax.block_until_ready(compiled(data, jax.random.PRNGKey(3 + rep)))
    times.append(time.perf_counter() - t0)
  seconds = float(np.median(times))
  finite = np.all(np.isfinite(np.asarray(data.qpos)), axis=1) & np.all(np.isfinite(np.asarray(data.qvel)), axis=1)
  return {"impl": impl, "warp_rne": rne, "batch": batch, "steps": steps, "reps": reps, "compile_s": compile_s,
          "seconds": seconds,
          "ms_per_env_step": 1e3 * seconds / steps, "env_steps_per_s": batch * steps / seconds,
          "physics_steps_per_s": batch * steps * frame_skip(game) / seconds,
          "nonfinite_share_at_end": float(1.0 - finite.mean())}


def one_env_step(game, impl, qpos, qvel, ctrl, max_con, max_efc, headroom):
  """qvel after one env step in `impl` from each (qpos, qvel, ctrl)."""
  model, template = models(game, impl, len(qpos), max_con, max_efc, headroom)
  data = batched_data(model, template, qpos, qvel, ctrl)
  return np.asarray(jax.jit(physics_loop(model, frame_skip(game)))(data).qvel, np.float64)


def rel_error(v, ref) -> dict:
  """Median, 99th percentile and max over worlds of max |v - ref| / (1 + max |ref|)."""
  err = np.max(np.abs(v - ref), axis=1) / (1.0 + np.max(np.abs(ref), axis=1))
  err = np.where(np.isfinite(err), err, np.inf)
  return {"median": float(np.median(err)), "p99": float(np.percentile(err, 99)), "max": float(np.max(err))}


def main(argv=None):
  from pcx import _runtime
  _runtime.setup()
  on_gpu = jax.devices()[0].platform == "gpu"
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--games", nargs="+", default=list(envs.ALL_ENVS), choices=list(envs.ALL_ENVS))
  p.add_argument("--batches", nargs="+", type=int, default=[64, 1024, 16384] if on_gpu else [4])
  p.add_argument("--impls", nargs="+", default=["jax", "warp"], choices=["jax", "warp"])
  p.add_argument("--steps", type=int, default=20, help="env steps per timed scan")
  p.add_argument("--reps", type=int, default=2)
  p.add_argument("--headroom", type=float, default=2.0, help="Warp buffers: this times the largest C counts")
  p.add_argument("--c-states", type=int, default=64, help="MuJoCo C rollouts for buffer sizes and fidelity")
  p.add_argument("--c-steps", type=int, default=40, help="env steps of each C rollout")
  p.add_argument("--fidelity-batch", type=int, default=64, help="0: no fidelity check")
  p.add_argument("--warp-rne", action="store_true", help="Warp: fill cfrc_ext in every physics step")
  p.add_argument("--deadline-s", type=float, default=0.0, help="stop starting rows after this (0: none)")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "warp_step.json"))
  args = p.parse_args(argv)
  if "warp" in args.impls and not warp_installed():
    print("warp_step: MJX's Warp implementation needs warp-lang (pip install warp-lang==1.18.0)", file=sys.stderr)
    return 2
  t_start = time.perf_counter()
  results = {"device": _io.device_info(), "args": vars(args), "games": {}}
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  for name in args.games:
    game = envs.make(name)
    m = game.mj_model
    qpos, qvel, ctrl, max_con, max_efc = c_states(game, args.c_states, args.c_steps)
    entry = {"candidate_pairs": int(m.npair), "solver": int(m.opt.solver), "iterations": int(m.opt.iterations),
             "ls_iterations_mjcf": int(m.opt.ls_iterations), "ls_iterations_jax": int(game.model.opt.ls_iterations),
             "tolerance": float(m.opt.tolerance), "frame_skip": frame_skip(game),
             "c_max_ncon": max_con, "c_max_nefc": max_efc, "timing": [], "fidelity": []}
    results["games"][name] = entry
    print(f"{name}: C max ncon {max_con}, nefc {max_efc}", flush=True)
    if args.fidelity_batch:
      k = min(args.fidelity_batch, len(qpos))
      qvels = {"c": c_step(game, qpos[:k], qvel[:k], ctrl[:k])}
      for impl in args.impls:
        qvels[impl] = one_env_step(game, impl, qpos[:k], qvel[:k], ctrl[:k], max_con, max_efc, args.headroom)
      for impl, ref in [(i, r) for i in args.impls for r in ("c", "jax") if r != i and r in qvels]:
        f = {"impl": impl, "against": ref, "worlds": k, **rel_error(qvels[impl], qvels[ref])}
        entry["fidelity"].append(f)
        print(f"  fidelity {impl:4s} against {ref:3s}: one env step, rel qvel error median {f['median']:.2e}"
              f" p99 {f['p99']:.2e} max {f['max']:.2e}", flush=True)
      _io.write_json(out, results)
    for batch in args.batches:
      for impl in args.impls:
        if args.deadline_s and time.perf_counter() - t_start > args.deadline_s:
          entry["timing"].append({"impl": impl, "batch": batch, "skipped": "deadline"})
          continue
        r = time_impl(game, impl, batch, args.steps, args.reps, max_con, max_efc, args.headroom, qpos, qvel,
                      rne=args.warp_rne and impl == "warp")
        entry["timing"].append(r)
        print(f"  {impl:4s} batch {batch:6d}: {r['ms_per_env_step']:8.2f} ms an env step, "
              f"{r['physics_steps_per_s'] / 1e6:7.3f}M physics steps/s, compile {r['compile_s']:.0f} s, "
              f"non-finite {r['nonfinite_share_at_end']:.2f}", flush=True)
        _io.write_json(out, results)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
