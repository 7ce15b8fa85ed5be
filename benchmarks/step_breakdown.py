"""Where a game step's time goes: the full step against variants with one piece changed, at one batch.

On a GPU the pieces of a jitted step fuse and overlap, so pieces timed apart do not add up; instead each
variant is the whole env step (5 physics steps, contact forces, the finite guard, observation and reward) with
one thing changed or removed, timed the same way (a jitted `lax.scan` of the vmapped step under uniform random
actions, median of `--reps`):

- `full`: the game's step as it ships (MJX line search 4, `envs.base.MJX_LS_ITERATIONS`; `newton4/ls8` is the
  step before that change).
- `physics`: the 5 physics steps alone (`mjx.step`), no contact forces, guard, observation or reward.
- `physics+rne`: the above plus `mjx.rne_postconstraint` (the contact forces the observation reads).
- `no_guard`: the full step without the finite guard's `where` over the whole `Data`.
- `no_rne`: the full step without `rne_postconstraint` (cfrc_ext left zero: not faithful, a cost figure).
- `newton<I>/ls<L>`: the full step with the solver's iterations / line-search iterations changed.
- `cg<I>/ls<L>`: the full step on the conjugate-gradient solver (no Cholesky of the Hessian per iteration).
- `elliptic`: elliptic friction cones (3 constraint rows per condim-3 contact where the pyramid has 4).
- `no_eulerdamp`: Euler without the implicit joint damping (one factorisation fewer per physics step).
- `no_contacts`: the full step with every collision pair removed (the cost of collisions and their rows).
- `thigh_pairs`: the full step with the ants' 16 thigh-thigh pairs across the agents added
  (`SceneSpec.cross_extra`; the H100 run of session 26 named the same two models `full` and `no_extra_pairs`).
- `rk4`: the full step on the original's integrator, RK4 (four forward passes a physics step) instead of Euler.
- `unroll5`: the 5 physics steps unrolled in the trace instead of a loop.
- `latency@<B>`: the full step at a small batch (the GPU is latency-bound there).

Also the share of envs that went non-finite at the end of each variant's scan (a variant that blows up under
random actions is not a candidate). Results as JSON with the device named.

    python -m benchmarks.step_breakdown --games run-to-goal-ants --batch 4096 --steps 20
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import pathlib
import sys
import time
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco

import envs
from envs import ant, scene
from envs.base import put_mjx_model
from pcx import _io
from pcx._io import device_info
from pcx.throughput import frame_skip, time_random_rollout

with open(os.devnull, "w") as _null:  # mujoco-mjx prints "Failed to import warp" without NVIDIA Warp
  _stdout, sys.stdout = sys.stdout, _null
  try:
    from mujoco import mjx
  finally:
    sys.stdout = _stdout


def with_model(game, mj_model, exact: bool = False):
  """A copy of `game` that steps `mj_model` (same bodies and indices; options or pairs changed), on the games'
  MJX settings (`envs.base.put_mjx_model`) or, `exact`, on the model's own options as they are."""
  g = copy.copy(game)
  g.mj_model = mj_model
  g.model = mjx.put_model(mj_model) if exact else put_mjx_model(mj_model)
  return g


def with_options(game, **opt):
  """A variant with solver options set; iteration counts given here are taken as they are."""
  m = mujoco.MjModel.from_xml_string(game.xml)
  for k, v in opt.items():
    if k == "disable":
      m.opt.disableflags |= int(v)
    else:
      setattr(m.opt, k, v)
  return with_model(game, m, exact="ls_iterations" in opt)


def without_pairs(game):
  root = ET.fromstring(game.xml)
  for c in root.findall("contact"):
    root.remove(c)
  return with_model(game, mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode")))


def with_thigh_pairs(game):
  """The ants' scene with their thighs paired across the agents (`SceneSpec.cross_extra`, 16 pairs more)."""
  spec = dataclasses.replace(game.scene_spec, cross_extra=((ant.THIGHS, ant.THIGHS),))
  return with_model(game, mujoco.MjModel.from_xml_string(scene.build_xml(spec)))


def step_fn(game, variant: str):
  """(state, actions[2, act]) -> state for one env of `game` under `variant`."""
  if variant in ("full", "no_eulerdamp", "no_contacts", "thigh_pairs", "elliptic", "rk4") or variant.startswith(
      ("newton", "cg", "latency")):
    return game.step

  def physics(data, ctrl, rne: bool, unroll: bool):
    data = data.replace(ctrl=ctrl)
    if unroll:
      for _ in range(frame_skip(game)):
        data = mjx.step(game.model, data)
    else:
      data = jax.lax.fori_loop(0, frame_skip(game), lambda _, d: mjx.step(game.model, d), data)
    return mjx.rne_postconstraint(game.model, data) if rne else data

  if variant in ("physics", "physics+rne"):
    def step(state, actions):
      data = physics(state.data, game.clip_actions(actions).reshape(-1), variant == "physics+rne", False)
      return state.replace(data=data, step=state.step + 1)
    return step

  guard = variant != "no_guard"
  rne = variant != "no_rne"
  unroll = variant == "unroll5"

  def step(state, actions):
    actions = game.clip_actions(actions)
    prev = state.data
    data = physics(prev, actions.reshape(-1), rne, unroll)
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    if guard:
      data = jax.tree.map(lambda new, old: jnp.where(finite, new, old), data, prev)
    reward, terminated, _, _, info_update = game._evaluate(prev, data, actions, state.info,
                                                         state.step + 1)
    info = {**state.info, **info_update, "nonfinite": ~finite}
    return state.replace(data=data, obs=game._observe(data, info, state.step + 1),
                         reward=jnp.where(finite, reward, 0.0).astype(jnp.float32),
                         terminated=terminated | ~finite, step=state.step + 1, info=info)
  return step


def time_variant(game, variant: str, batch: int, steps: int, reps: int) -> dict:
  compile_s, seconds, state = time_random_rollout(game, jax.vmap(step_fn(game, variant)), batch, steps, reps)
  q = state.data.qpos.reshape(batch, -1)
  nonfinite = float(jnp.mean(~jnp.all(jnp.isfinite(q), axis=-1) | state.info["nonfinite"]))
  return {"variant": variant, "batch": batch, "steps": steps, "reps": reps, "compile_s": compile_s,
          "seconds": seconds, "env_step_us": seconds / steps * 1e6,
          "physics_steps_per_s": batch * steps * frame_skip(game) / seconds, "nonfinite_share": nonfinite}


def variants_of(game, names, latency_batch):
  out = []
  for v in names:
    if v.startswith("newton"):
      it, ls = v[len("newton"):].split("/ls")
      out.append((v, with_options(game, iterations=int(it), ls_iterations=int(ls)), None))
    elif v.startswith("cg"):  # the conjugate-gradient solver: no Cholesky of the nv x nv Hessian
      it, ls = v[len("cg"):].split("/ls")
      out.append((v, with_options(game, solver=mujoco.mjtSolver.mjSOL_CG, iterations=int(it),
                                  ls_iterations=int(ls)), None))
    elif v == "elliptic":  # 3 rows per condim-3 contact instead of the pyramid's 4
      out.append((v, with_options(game, cone=mujoco.mjtCone.mjCONE_ELLIPTIC), None))
    elif v == "no_eulerdamp":
      out.append((v, with_options(game, disable=mujoco.mjtDisableBit.mjDSBL_EULERDAMP), None))
    elif v == "no_contacts":
      out.append((v, without_pairs(game), None))
    elif v == "thigh_pairs":
      out.append((v, with_thigh_pairs(game), None))
    elif v == "rk4":  # the original's integrator (4 forward passes a physics step)
      out.append((v, with_options(game, integrator=mujoco.mjtIntegrator.mjINT_RK4), None))
    elif v == "latency":
      out.append((f"latency@{latency_batch}", game, latency_batch))
    else:
      out.append((v, game, None))
  return out


DEFAULT_VARIANTS = ("full", "physics", "physics+rne", "no_guard", "no_rne", "newton2/ls4", "newton1/ls4",
                    "newton4/ls1", "no_eulerdamp", "no_contacts", "unroll5", "latency")


def main(argv=None):
  from pcx import _runtime
  _runtime.setup()
  on_gpu = jax.devices()[0].platform == "gpu"
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--games", nargs="+", default=["run-to-goal-ants"], choices=list(envs.ALL_ENVS))
  p.add_argument("--batch", type=int, default=4096 if on_gpu else 16)
  p.add_argument("--latency-batch", type=int, default=64)
  p.add_argument("--steps", type=int, default=20 if on_gpu else 5)
  p.add_argument("--reps", type=int, default=3)
  p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
  p.add_argument("--deadline-s", type=float, default=1e9, help="stop starting new variants after this")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "step_breakdown.json"))
  args = p.parse_args(argv)
  t_start = time.perf_counter()
  results = {"device": device_info(), "games": {}}
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  for name in args.games:
    game = envs.make(name)
    rows = results["games"].setdefault(name, [])
    for label, g, batch in variants_of(game, args.variants, args.latency_batch):
      if time.perf_counter() - t_start > args.deadline_s:
        print(f"deadline: {label} not run", flush=True)
        continue
      variant = "full" if label.startswith("latency") else label
      r = time_variant(g, variant, batch or args.batch, args.steps, args.reps)
      r["variant"] = label
      base = next((x for x in rows if x["variant"] == "full"), None)
      if base is not None:
        r["time_vs_full"] = r["env_step_us"] / base["env_step_us"]
      rows.append(r)
      print(f"{name:26s} {label:14s} batch {r['batch']:6d}: {r['env_step_us']:9.1f} us/env step "
            f"{r['physics_steps_per_s'] / 1e6:7.3f}M phys/s  x{r.get('time_vs_full', 1.0):.2f} of full  "
            f"compile {r['compile_s']:.0f}s nonfinite {r['nonfinite_share']:.3f}", flush=True)
      _io.write_json(out, results)
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
