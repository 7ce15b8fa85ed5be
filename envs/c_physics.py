"""The MuJoCo C physics backend: a game's physics steps in MuJoCo C, called from JAX (`physics="c"`).

MJX on a CPU steps these scenes ten times slower than MuJoCo C (run-to-goal ants at batch 16 on the 2-core CPU:
379 env steps/s in MJX, 4019 with this backend, 5554 for its C loop alone; benchmarks/physics_backends.py). With this backend `Game.physics` (frame_skip x
`mj_step`, then `mj_rnePostConstraint`) and the forward pass of `Game.reset` run in MuJoCo C through
`jax.pure_callback`; everything else (observations, rewards, rules, the detector, PPO) stays the same JAX code
in the same jitted program. MJX stays the default (`envs.make(name)`), and the one to use on a GPU: a callback
leaves the accelerator for the host on every env step.

What it does:
- One host call per env step for a whole vmapped batch (`vmap_method="broadcast_all"`): the callback gets
  every env's state with the batch axes leading and loops over the envs (in `threads` threads, each with its
  own MjData, when that helps; `PCX_C_THREADS`, default 1).
- A pure function of its inputs: each env's full integration state (qpos, qvel, qacc_warmstart, ctrl, time;
  the games have no activations, mocap bodies or user data) is set before stepping, so the result depends on
  nothing but the call's arguments, whatever order jit runs the calls in.
- It steps `game.mj_model` itself, the model MJX steps (same pruned pairs, options, integrator, solver),
  looked up at trace time, so a game copy with another model (`pcx.detect.confirm.without_agent_contacts`)
  steps its own.
- It fills back into the `mjx.Data` every field the games read after a step: qpos, qvel, qacc_warmstart (so
  steps chain with C's warm start), qacc, time, xpos, xquat, xmat, xipos, subtree_com, cvel, qfrc_actuator,
  `_impl.cinert`, `_impl.cfrc_ext` and the contact list `_impl.contact` (geom1, geom2, geom, dist). MJX's
  contact list has a fixed size, one slot per possible contact of the explicit pairs; C lists only the contacts
  within their margin. C's contacts go into the first slots (if there were ever more than the slots, the ones
  between the two agents and the deepest first: `Game.agents_touching` reads those), the others get geom -1
  and dist +1e10, so they never count. Other fields keep the values they had (reset's), and are not to be read
  on this backend.
- Instability: MuJoCo C resets its MjData (mj_resetData) with a warning on a bad qacc, qpos or qvel, where
  MJX goes NaN; this backend watches the warning counters (and bad controls, and non-finite inputs) and returns
  NaN qpos and qvel instead, so that the finite guard of `Game.step` ends the game with `info["nonfinite"]`
  exactly as on MJX.

How close to MJX (tests/envs/test_c_physics.py): at reset and for steps in the air, to float32 rounding (C
computes in float64, the games' arrays are float32). They part where the games' Newton solver (4 iterations)
stops unconverged: at a hard joint-limit impact three physics steps of an ant parted by 1.2 rad/s in a joint
velocity (C 0.5 and MJX 1.2 from the converged answer, on which both agree to 2e-6); and in ground contact one env step
differs by up to ~1 rad/s even with converged solvers (MJX's and C's contact geometry and float32 against float64
solves). So a C run is the same physics and a different run: chaotic games part after a few steps, and
detection checkpoints do not resume across backends (`pcx.detect.run._run_identity`).
"""

from __future__ import annotations

import concurrent.futures
import os
import queue
import threading
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

BACKENDS = ("mjx", "c")
"""The physics backends of the games: MJX (the default) and MuJoCo C through a host callback."""
EMPTY_DIST = 1e10
"""`dist` of a contact slot that C left empty: far from any contact, never touching."""
THREADS_ENV = "PCX_C_THREADS"
_BAD_STATE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                       mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADCTRL)
_FLOAT_FIELDS = ("qpos", "qvel", "qacc_warmstart", "qacc", "xpos", "xquat", "xmat", "xipos", "subtree_com",
                 "cvel", "qfrc_actuator", "cinert", "cfrc_ext")
"""The float fields copied back from each MjData (the `_impl` ones: cinert, cfrc_ext)."""
_IMPL_FIELDS = ("cinert", "cfrc_ext")


def check_backend(physics: str) -> str:
  """`physics` if it names a backend, else ValueError with one line."""
  if physics not in BACKENDS:
    raise ValueError(f"unknown physics backend {physics!r}; known: {', '.join(BACKENDS)}")
  return physics


def default_threads() -> int:
  """Threads a callback uses: `$PCX_C_THREADS`, else 1 (measured: see README, physics backends)."""
  text = os.environ.get(THREADS_ENV, "1")
  try:
    value = int(text)
  except ValueError:
    raise ValueError(f"${THREADS_ENV} must be a positive integer, got {text!r}") from None
  if value < 1:
    raise ValueError(f"${THREADS_ENV} must be a positive integer, got {text!r}")
  return value


class Runner:
  """Steps a batch of states of one MjModel in MuJoCo C (host side of the callback; numpy in, numpy out)."""

  def __init__(self, mj_model: mujoco.MjModel, frame_skip: int, geom_owner: np.ndarray, nslots: int,
               threads: int | None = None):
    if mj_model.na or mj_model.nmocap or mj_model.nuserdata or mj_model.nplugin:
      raise NotImplementedError("the C backend sets qpos, qvel, qacc_warmstart, ctrl and time only: this model "
                                "has activations, mocap bodies, user data or plugins")
    self.model = mj_model
    self.frame_skip = int(frame_skip)
    self.nslots = int(nslots)
    self.geom_owner = np.asarray(geom_owner[:mj_model.ngeom], np.int32)
    self.threads = default_threads() if threads is None else int(threads)
    # MjData pool: a callback runs on one of XLA's threads, whose Python thread state (and any threading.local)
    # is made and dropped on every call, so the datas live here and are lent out per call (calls may overlap).
    self._free: queue.SimpleQueue[mujoco.MjData] = queue.SimpleQueue()
    self._pool: concurrent.futures.ThreadPoolExecutor | None = None
    m = mj_model
    shapes = {"qpos": (m.nq,), "qvel": (m.nv,), "qacc_warmstart": (m.nv,), "qacc": (m.nv,),
              "xpos": (m.nbody, 3), "xquat": (m.nbody, 4), "xmat": (m.nbody, 3, 3), "xipos": (m.nbody, 3),
              "subtree_com": (m.nbody, 3), "cvel": (m.nbody, 6), "qfrc_actuator": (m.nv,),
              "cinert": (m.nbody, 10), "cfrc_ext": (m.nbody, 6)}
    self.shapes = {k: shapes[k] for k in _FLOAT_FIELDS}

  def _borrow(self) -> mujoco.MjData:
    try:
      return self._free.get_nowait()
    except queue.Empty:
      return mujoco.MjData(self.model)

  def __call__(self, nstep: int, qpos, qvel, qacc_warmstart, ctrl, time):
    """Outputs (float fields..., time, geom1, geom2, dist) with the inputs' leading batch axes.

    nstep: physics steps (`mj_step`) before `mj_rnePostConstraint`; 0: `mj_forward` instead (reset).
    """
    batch = np.shape(qpos)[:-1]
    n = int(np.prod(batch, dtype=np.int64))
    flat = lambda x, width: np.asarray(x, np.float64).reshape((n, width))
    m = self.model
    ins = (flat(qpos, m.nq), flat(qvel, m.nv), flat(qacc_warmstart, m.nv), flat(ctrl, m.nu),
           np.asarray(time, np.float64).reshape(n))
    outs = {k: np.empty((n,) + s, np.float32) for k, s in self.shapes.items()}
    outs["time"] = np.empty((n,), np.float32)
    outs["geom1"] = np.full((n, self.nslots), -1, np.int32)
    outs["geom2"] = np.full((n, self.nslots), -1, np.int32)
    outs["dist"] = np.full((n, self.nslots), EMPTY_DIST, np.float32)
    if self.threads <= 1 or n <= 1:
      self._run(nstep, ins, outs, range(n))
    else:
      if self._pool is None:
        self._pool = concurrent.futures.ThreadPoolExecutor(self.threads, thread_name_prefix="pcx-c-physics")
      parts = np.array_split(np.arange(n), min(self.threads, n))
      for f in [self._pool.submit(self._run, nstep, ins, outs, p) for p in parts]:
        f.result()
    order = (*_FLOAT_FIELDS, "time", "geom1", "geom2", "dist")
    return tuple(outs[k].reshape(batch + outs[k].shape[1:]) for k in order)

  def _run(self, nstep: int, ins, outs, envs) -> None:
    d = self._borrow()
    try:
      self._run_on(d, nstep, ins, outs, envs)
    finally:
      self._free.put(d)

  def _run_on(self, d: mujoco.MjData, nstep: int, ins, outs, envs) -> None:
    m = self.model
    qpos, qvel, warm, ctrl, time = ins
    for i in envs:
      if not (np.isfinite(qpos[i]).all() and np.isfinite(qvel[i]).all() and np.isfinite(warm[i]).all()
              and np.isfinite(ctrl[i]).all() and np.isfinite(time[i])):
        self._nan(outs, i)
        continue
      for w in _BAD_STATE_WARNINGS:
        d.warning[w].number = 0
      d.qpos[:] = qpos[i]
      d.qvel[:] = qvel[i]
      d.qacc_warmstart[:] = warm[i]
      d.ctrl[:] = ctrl[i]
      d.time = time[i]
      if nstep == 0:
        mujoco.mj_forward(m, d)
      else:
        for _ in range(nstep):
          mujoco.mj_step(m, d)
      if any(d.warning[w].number for w in _BAD_STATE_WARNINGS):
        self._nan(outs, i)
        continue
      mujoco.mj_rnePostConstraint(m, d)
      for k in _FLOAT_FIELDS:
        outs[k][i] = getattr(d, k).reshape(self.shapes[k])
      outs["time"][i] = d.time
      self._contacts(d, outs, i)

  def _contacts(self, d: mujoco.MjData, outs, i: int) -> None:
    ncon = d.ncon
    if ncon == 0:
      return
    g1, g2, dist = d.contact.geom1, d.contact.geom2, d.contact.dist
    if ncon > self.nslots:
      o1, o2 = self.geom_owner[g1], self.geom_owner[g2]
      cross = (o1 >= 0) & (o2 >= 0) & (o1 != o2)
      keep = np.lexsort((dist, ~cross))[:self.nslots]
      g1, g2, dist, ncon = g1[keep], g2[keep], dist[keep], self.nslots
    outs["geom1"][i, :ncon] = g1
    outs["geom2"][i, :ncon] = g2
    outs["dist"][i, :ncon] = dist

  def cross_wrench(self, qpos, qvel, qacc_warmstart, ctrl, time):
    """[..., nbody, 6] the part of `cfrc_ext` due to the contacts between the two agents, at each env's state:
    a forward pass, `mj_rnePostConstraint` with every constraint force and again with the cross-agent
    contacts' rows set to zero; the difference. Non-finite inputs give zeros."""
    batch = np.shape(qpos)[:-1]
    n = int(np.prod(batch, dtype=np.int64))
    m = self.model
    flat = lambda x, width: np.asarray(x, np.float64).reshape((n, width))
    qpos, qvel, warm, ctrl = flat(qpos, m.nq), flat(qvel, m.nv), flat(qacc_warmstart, m.nv), flat(ctrl, m.nu)
    time = np.asarray(time, np.float64).reshape(n)
    out = np.zeros((n, m.nbody, 6), np.float32)
    d = self._borrow()
    try:
      for i in range(n):
        if not (np.isfinite(qpos[i]).all() and np.isfinite(qvel[i]).all() and np.isfinite(warm[i]).all()):
          continue
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.ctrl[:], d.time = qpos[i], qvel[i], warm[i], ctrl[i], time[i]
        mujoco.mj_forward(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        full = d.cfrc_ext.copy()
        ncon = d.ncon
        if ncon == 0:
          continue
        con = d.contact
        o1, o2 = self.geom_owner[con.geom1], self.geom_owner[con.geom2]
        cross = np.nonzero((o1 >= 0) & (o2 >= 0) & (o1 != o2) & (con.efc_address >= 0))[0]
        if len(cross) == 0:
          continue
        if m.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL:
          raise NotImplementedError("cross_wrench: only pyramidal friction cones")
        for c in cross:
          dim = int(con.dim[c])
          rows = 1 if dim == 1 else 2 * (dim - 1)
          d.efc_force[con.efc_address[c]:con.efc_address[c] + rows] = 0.0
        mujoco.mj_rnePostConstraint(m, d)
        out[i] = full - d.cfrc_ext
    finally:
      self._free.put(d)
    return out.reshape(batch + (m.nbody, 6))

  @staticmethod
  def _nan(outs, i: int) -> None:
    for k in (*_FLOAT_FIELDS, "time"):
      outs[k][i] = np.nan


_runners: dict[tuple[int, int], tuple[Any, Runner]] = {}
_runners_lock = threading.Lock()


def runner_for(game, nslots: int) -> Runner:
  """The game's runner, one per (MjModel, frame_skip, contact slots); the model is kept alive so that its id is
  not reused."""
  key = (id(game.mj_model), int(game.frame_skip), int(nslots))
  with _runners_lock:
    hit = _runners.get(key)
    if hit is None or hit[0] is not game.mj_model:
      hit = (game.mj_model, Runner(game.mj_model, game.frame_skip, np.asarray(game._geom_owner_table), nslots))
      _runners[key] = hit
    return hit[1]


def _callback(game, data, ctrl, nstep: int):
  nslots = data._impl.contact.dist.shape[-1]
  runner = runner_for(game, nslots)
  floats = tuple(jax.ShapeDtypeStruct(runner.shapes[k], jnp.float32) for k in _FLOAT_FIELDS)
  shapes = (*floats, jax.ShapeDtypeStruct((), jnp.float32),
            jax.ShapeDtypeStruct((nslots,), jnp.int32), jax.ShapeDtypeStruct((nslots,), jnp.int32),
            jax.ShapeDtypeStruct((nslots,), jnp.float32))
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  outs = jax.pure_callback(
      lambda *a: runner(nstep, *a), shapes, f32(data.qpos), f32(data.qvel), f32(data.qacc_warmstart),
      f32(ctrl), f32(data.time), vmap_method="broadcast_all")
  named = dict(zip((*_FLOAT_FIELDS, "time", "geom1", "geom2", "dist"), outs))
  contact = data._impl.contact.replace(
      geom1=named["geom1"], geom2=named["geom2"], dist=named["dist"],
      geom=jnp.stack([named["geom1"], named["geom2"]], axis=-1))
  impl = data._impl.replace(contact=contact, **{k: named[k].astype(getattr(data._impl, k).dtype)
                                                 for k in _IMPL_FIELDS})
  plain = {k: named[k].astype(getattr(data, k).dtype) for k in (*_FLOAT_FIELDS, "time") if k not in _IMPL_FIELDS}
  return data.replace(_impl=impl, **plain)


def physics(game, data, ctrl):
  """`game.frame_skip` C steps of `data` with `ctrl` held, then the contact forces (as `Game.physics` on MJX)."""
  return _callback(game, data.replace(ctrl=ctrl), jnp.asarray(ctrl), game.frame_skip)


def forward(game, data):
  """C's forward pass and contact forces of `data` (as reset's `mjx.forward` + `mjx.rne_postconstraint`)."""
  return _callback(game, data, data.ctrl, 0)


def cfrc_ext_without_cross(game, data):
  """`data._impl.cfrc_ext` less the contact forces between the two agents (`Game.cfrc_ext_without_opponent` on
  this backend): the cross-agent part is measured in MuJoCo C at the state `data` holds (`Runner.cross_wrench`;
  a forward pass there, so with no contact between the agents the result is `cfrc_ext` exactly)."""
  nslots = data._impl.contact.dist.shape[-1]
  runner = runner_for(game, nslots)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  shape = jax.ShapeDtypeStruct((game.mj_model.nbody, 6), jnp.float32)
  cross = jax.pure_callback(runner.cross_wrench, shape, f32(data.qpos), f32(data.qvel), f32(data.qacc_warmstart),
                            f32(data.ctrl), f32(data.time), vmap_method="broadcast_all")
  return data._impl.cfrc_ext - cross.astype(data._impl.cfrc_ext.dtype)
