"""The host-side driver of a detection: chunks of jitted iterations, progress, checkpoints, the report.

`detect(...)` is the Python API the CLI (`python -m pcx.detect`) calls; it takes any policy with the pcx policy
interface and its params. Side effects (files, printing) live here, never in the jitted functions of `core`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _io, checkpoint
from pcx.detect import anomaly, core, shard
from pcx.detect import confirm as confirm_mod

STATE_DIR = "checkpoint"
DEFAULT_CONFIRM = confirm_mod.ConfirmConfig()
"""The confirmation `detect` and `screen` run unless told otherwise (16 replays per condition; pcx/detect/confirm.py)."""


_versions = _io.versions
_device = _io.device_info


def _progress(it: int, total: int, tdsr: float, elapsed: float, stream=None) -> None:
  stream = sys.stderr if stream is None else stream  # looked up per call (a test may have replaced it)
  done = it / total
  left = elapsed / done * (1 - done) if done > 0 else float("nan")
  bar = "#" * int(30 * done) + "-" * (30 - int(30 * done))
  stream.write(f"\r[{bar}] iteration {it}/{total}  TDSR {tdsr:6.1%}  elapsed {elapsed:6.0f}s  left {left:6.0f}s")
  if it >= total:
    stream.write("\n")
  stream.flush()


def _stage(line: str, stream=None) -> None:
  """One progress line before a long silent step (a compile, the reference runs), so that a run is never mute."""
  stream = sys.stderr if stream is None else stream
  stream.write(f"[pcx.detect] {line}\n")
  stream.flush()


class _Programs(NamedTuple):
  """The jitted programs of one kind of detection (game, target policy, config, agents per program)."""
  detector: core.Detector
  init: Callable[..., Any]
  reference: Callable[..., Any]
  run_chunk: Callable[..., Any]


def _build_programs(game, target_policy, config: core.DetectConfig, num_agents: int) -> _Programs:
  detector = core.make_detector(game, target_policy, config)
  reference = jax.jit(jax.vmap(detector.reference_returns, in_axes=(0, None, None), axis_size=num_agents),
                      static_argnums=2)
  per_seed = jax.vmap(detector.run_chunk, in_axes=(0, None, None, None))
  run_chunk = jax.jit(jax.vmap(per_seed, in_axes=(0, 0, 0, None), axis_size=num_agents), static_argnums=3)
  return _Programs(detector, jax.jit(jax.vmap(detector.init)), reference, run_chunk)


def _build_confirm_programs(game, target_policy, config: core.DetectConfig, confirm):
  confirmer = confirm_mod.make_confirmer(game, target_policy, config, confirm)
  return confirmer.conditions, jax.jit(confirmer.reference), jax.jit(confirmer.replay)


def _memoized(build: Callable[..., Any], maxsize: int = 8) -> Callable[..., Any]:
  """`build`, remembered per arguments in this process.

  jax keeps a traced and compiled program per function object, and `core.make_detector` makes new functions
  on every call: without this, every `detect`/`screen` call traces the game's step again (minutes for an MJX
  game on a CPU, more than running a small detection), even a resume or a rerun of the same kind of run in the
  same process (the tests, a script over a zoo). Arguments are compared as they compare themselves (games and
  hand-written policies by identity, configs and `MLPPolicy` by value); arguments that cannot be hashed are
  built afresh each time.
  """
  cached = functools.lru_cache(maxsize=maxsize)(build)

  @functools.wraps(build)
  def get(*args):
    try:
      hash(args)
    except TypeError:
      return build(*args)
    return cached(*args)

  get.cache_clear = cached.cache_clear
  return get


_programs = _memoized(_build_programs)
_confirm_programs = _memoized(_build_confirm_programs)


def detect(game, target_policy, target_params, config: core.DetectConfig, *, seeds: int = 8,
           iterations: int = 2500, key: jax.Array | int = 0, chunk: int = 25, early_stop: bool = False,
           out_dir: str | os.PathLike | None = None, resume: bool = False, progress: bool = True,
           target_name: str = "target", on_chunk: Callable[[int], None] | None = None,
           devices: int | None = None,
           confirm: confirm_mod.ConfirmConfig | None = DEFAULT_CONFIRM):
  """Run PolicyCleanse on one target over `seeds` environment seeds; returns (report dict, seed states).

  `confirm`: after every chunk, replay the trigger of each seed that had a success in it and is not yet
  confirmed (`pcx.detect.confirm`); the report's `confirmed_verdict`/`confirmed_tdsr` count only those that
  reproduce. None: the paper's raw verdict only.

  With `out_dir`, the seed states are checkpointed atomically after each chunk and `resume=True` continues from
  the last one (the same report as an uninterrupted run with the same chunk: iterations are deterministic given
  the key). The checkpoint records what the run is (game, target and a hash of its params, config, seeds, key);
  a checkpoint of another run, or one with more iterations than `iterations`, raises `CheckpointError` before
  anything is compiled. `devices`: spread the seeds over this many local devices (None: all; see `screen`).
  """
  reports, seed_states = screen(game, target_policy, [target_params], config, seeds=seeds, iterations=iterations,
                                key=key, chunk=chunk, early_stop=early_stop, out_dir=out_dir, resume=resume,
                                progress=progress, target_names=[target_name], on_chunk=on_chunk,
                                devices=devices, confirm=confirm)
  return reports[0], jax.tree.map(lambda x: x[0], seed_states)


def stack_params(params_list: list[Any]) -> Any:
  """One pytree with a leading agent axis from several agents' params of the same architecture."""
  shapes = [jax.tree.map(lambda x: (np.shape(x), str(np.asarray(x).dtype)), p) for p in params_list]
  for i, sh in enumerate(shapes[1:], 1):
    if jax.tree.structure(sh) != jax.tree.structure(shapes[0]) or jax.tree.leaves(sh) != jax.tree.leaves(shapes[0]):
      raise ValueError(f"agent {i} has another architecture than agent 0; screen agents of one architecture "
                       "together")
  return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *params_list)


def screen(game, target_policy, targets_params: list[Any], config: core.DetectConfig, *, seeds: int = 8,
           iterations: int = 2500, key: jax.Array | int = 0, chunk: int = 25, early_stop: bool = False,
           out_dir: str | os.PathLike | None = None, resume: bool = False, progress: bool = True,
           target_names: list[str] | None = None, on_chunk: Callable[[int], None] | None = None,
           devices: int | None = None,
           confirm: confirm_mod.ConfirmConfig | None = DEFAULT_CONFIRM):
  """PolicyCleanse on several targets of one architecture at once: agents x seeds in one jitted program.

  Every agent gets the same `seeds` environment seeds and keys that `detect` gives it alone, and agents do not
  interact: agent i's report does not depend on which agents share its batch. It matches
  `detect(..., targets_params[i])`'s in the verdict, but not bit for bit: XLA compiles a batch of another size
  into other float reductions, and contact dynamics amplify last-bit differences over the M observing steps
  (seen here: the MAD statistics of R_arr moved by a few percent). `early_stop`: stop once every agent has a seed whose find is confirmed (with `confirm=None`: a seed that found a trigger). `devices`: the seed axis is
  split over this many local devices (None: all of them; `pcx.detect.shard`), the largest count that divides
  `seeds`; agents' params and statistics are replicated. Checkpoint and resume as `detect`.

  Returns:
    (one report dict per agent, seed states with leading [agents, seeds] axes).
  """
  if isinstance(key, int):
    key = jax.random.PRNGKey(key)
  num_agents = len(targets_params)
  if num_agents < 1:
    raise ValueError("screen needs at least one target")
  names = list(target_names) if target_names is not None else [f"target{i}" for i in range(num_agents)]
  if len(names) != num_agents:
    raise ValueError(f"{len(names)} target names for {num_agents} targets")
  stacked = stack_params(targets_params)
  t_start = time.time()
  programs = _programs(game, target_policy, config, num_agents)
  k_ref, k_seeds = jax.random.split(key)
  seed_keys = jax.random.split(k_seeds, seeds)
  identity = _run_identity(game, names, targets_params, config, seeds, key, confirm)
  state_dir = pathlib.Path(out_dir) / STATE_DIR if out_dir is not None else None
  lead = lambda tree: jax.tree.map(
      lambda x: jax.ShapeDtypeStruct((num_agents,) + x.shape, x.dtype), tree)
  loaded = None
  if resume and state_dir is not None and checkpoint.has_train_state(state_dir):
    loaded = _load_checkpoint(state_dir, identity, iterations,
                              lambda: lead(jax.eval_shape(programs.init, seed_keys)), num_agents,
                              _empty_confirmation(num_agents, seeds, confirm, game, config))
  mesh = shard.seed_mesh(devices)
  mesh = shard.seed_mesh(shard.usable_devices(seeds, mesh))
  sharded = mesh.devices.size > 1
  if progress:
    _stage(f"reference runs (R_arr): {config.reference_runs} games of each of {num_agents} target(s) against a "
           "still opponent (the first run of a program compiles it) ...")
  t_ref = time.time()
  r_arr = programs.reference(stacked, k_ref, config.reference_runs)  # [A, runs]; NaN: the game went non-finite
  stats = jax.vmap(anomaly.mad_statistics)(r_arr)
  if progress:
    jax.block_until_ready(stats)
    _stage(f"reference runs done in {time.time() - t_ref:.0f}s; detector: {seeds} seed(s) x {num_agents} "
           f"target(s), iterations {0 if loaded is None else loaded[2]}-{iterations} in chunks of {chunk} (the first chunk "
           "compiles; progress after each chunk) ...")
  _check_reference(np.asarray(stats.count), config.reference_runs, names)
  outputs: list[core.IterationOutput] = []
  confirmation = _Confirmation(game, target_policy, config, confirm, stacked, stats, k_ref,
                               jax.random.fold_in(key, 0xC0F), num_agents, seeds)
  if loaded is None:
    one_agent = programs.init(seed_keys)
    seed_states = jax.tree.map(lambda x: jnp.broadcast_to(x[None], (num_agents,) + x.shape), one_agent)
    done_iters = 0
  else:
    seed_states, done_outputs, done_iters, confirmation.state = loaded
    outputs.append(done_outputs)
  if sharded:
    seed_states = shard.place(seed_states, mesh, seed_axis=1)
    stacked, stats = shard.replicate(stacked, mesh), shard.replicate(stats, mesh)
  # An early-stopped run that was interrupted after its last checkpoint stops here, as it did then.
  stopped = early_stop and _every_agent_found(seed_states, confirmation)
  while done_iters < iterations and not stopped:
    n = min(chunk, iterations - done_iters)
    seed_states, out = programs.run_chunk(seed_states, stacked, stats, n)
    outputs.append(jax.tree.map(np.asarray, out))
    confirmation.after_chunk(seed_states, done_iters, done_iters + n)
    done_iters += n
    found = np.asarray(seed_states.found)  # [A, K]
    if state_dir is not None:
      merged = core.IterationOutput(*[np.concatenate(x, axis=-1) for x in zip(*outputs)])
      checkpoint.save_train_state(state_dir, {"seeds": seed_states, "outputs": merged._asdict(),
                                              "confirm": confirmation.state},
                                  metadata={"iterations": done_iters, "target": names[0], "targets": names,
                                            "run": identity})
    if progress:
      _progress(done_iters, iterations, float(found.mean()), time.time() - t_start)
    if on_chunk is not None:
      on_chunk(done_iters)
    stopped = early_stop and _every_agent_found(seed_states, confirmation)
  merged = core.IterationOutput(*[np.concatenate(x, axis=-1) for x in zip(*outputs)])
  wall = time.time() - t_start
  r_arr = np.asarray(r_arr)
  seed_states = jax.device_get(seed_states) if sharded else seed_states
  reports = []
  for a in range(num_agents):
    def pick(tree, a=a):
      return jax.tree.map(lambda leaf, a=a: leaf[a], tree)

    report = _report(game, config, names[a], seeds, done_iters, pick(stats), r_arr[a],
                     core.IterationOutput(*[x[a] for x in merged]), pick(seed_states), wall, early_stop)
    report.update(confirmation.report(a, done_iters))
    report["run_seed_key"] = identity["key"]
    report["screened_with"] = num_agents
    report["devices"] = int(mesh.devices.size)
    reports.append(report)
  return reports, seed_states


def _every_agent_found(seed_states, confirmation: _Confirmation) -> bool:
  """Whether an early-stopped run is done: every agent has a seed whose find counts. With the confirmation
  stage on, only a confirmed find counts (a raw find may be a push; stopping there would leave a Trojan whose
  real trigger comes later unconfirmed); without it, the paper's raw find."""
  if confirmation.confirm is not None:
    return bool((confirmation.state["confirmed_iteration"] >= 0).any(axis=1).all())
  return bool(np.asarray(seed_states.found).any(axis=1).all())


def _check_reference(finite_counts: np.ndarray, runs: int, names: list[str]) -> None:
  """Raises `core.NonFiniteTargetError` for a target most of whose reference games went non-finite."""
  for name, count in zip(names, finite_counts):
    if count < core.MIN_FINITE_REFERENCE_SHARE * runs:
      raise core.NonFiniteTargetError(
          f"the target {name!r} made {runs - int(count)} of its {runs} reference games non-finite (NaN "
          "actions or observations?): no R_arr to judge it against; check the agent's params (e.g. obs_norm)")


def params_sha256(params) -> str:
  """sha256 of a params tree's leaves (names, dtypes, shapes, bytes): what a checkpoint records of its target."""
  digest = hashlib.sha256()
  for name, arr in sorted(checkpoint.flatten_pytree(jax.device_get(params)).items()):
    digest.update(f"{name}:{arr.dtype}:{arr.shape}:".encode())
    digest.update(np.ascontiguousarray(arr).tobytes())
  return digest.hexdigest()


def _run_identity(game, names, targets_params, config, seeds, key, confirm=None) -> dict[str, Any]:
  """What a checkpoint must share with the run that resumes it (JSON-able); one target: scalar fields."""
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  hashes = [params_sha256(p) for p in targets_params]
  one = len(names) == 1
  identity = {"game": game.name, "target": names[0] if one else list(names),
              "target_params_sha256": hashes[0] if one else hashes, "seeds": seeds,
              "key": np.asarray(key).tolist(), "config": json.loads(json.dumps(dataclasses.asdict(config))),
              "confirm": None if confirm is None else dataclasses.asdict(confirm)}
  # The physics backend (envs/c_physics.py) makes another run: C and MJX trajectories part after a few steps.
  # MJX runs carry no entry, so that their checkpoints from before the backends existed still resume.
  physics = getattr(game, "physics_backend", "mjx")
  if physics != "mjx":
    identity["physics"] = physics
  return identity


def _load_checkpoint(state_dir: pathlib.Path, identity: dict[str, Any], iterations: int,
                     seeds_template: Callable[[], Any], num_agents: int = 1, confirm_template=None):
  """(seed states, outputs so far, iterations done) from `state_dir`, checked against this run.

  `seeds_template()` gives the seed states' shapes (it traces the game's reset: called only for a checkpoint
  of this run).
  """
  metadata = checkpoint.read_train_state_metadata(state_dir)
  done = _check_metadata(metadata, identity, iterations)
  seeds = identity["seeds"]
  template = {"seeds": seeds_template(), "outputs": _empty_outputs((num_agents, seeds), done),
              "confirm": confirm_template}
  loaded = checkpoint.load_train_state(state_dir, template)
  outputs = core.IterationOutput(**{k: np.asarray(v) for k, v in loaded["outputs"].items()})
  confirm_state = jax.tree.map(np.array, loaded["confirm"])
  return jax.tree.map(jnp.asarray, loaded["seeds"]), outputs, done, confirm_state


def _check_metadata(metadata: dict[str, Any], identity: dict[str, Any], iterations: int) -> int:
  """The iterations a checkpoint's metadata says are done; `CheckpointError` where it is of another run or has
  more iterations than `iterations`."""
  saved = metadata.get("run")
  if saved != identity:
    if not isinstance(saved, dict):
      raise checkpoint.CheckpointError("the checkpoint does not say which run it belongs to")
    differ = sorted(k for k in {*identity, *saved} if saved.get(k) != identity.get(k))
    raise checkpoint.CheckpointError(
        f"the checkpoint belongs to another run (it differs in {', '.join(differ)}); use another --out, or the "
        "same arguments")
  done = metadata.get("iterations")
  if type(done) is not int or done <= 0:
    raise checkpoint.CheckpointError(f"the checkpoint's iteration count {done!r} is not a positive integer")
  if done > iterations:
    raise checkpoint.CheckpointError(
        f"the checkpoint has {done} iterations, more than the {iterations} asked for")
  return done


def check_resume(game, targets_params: list[Any], config: core.DetectConfig, *, target_names: list[str],
                 seeds: int, iterations: int, key: jax.Array | int = 0, out_dir: str | os.PathLike,
                 confirm: confirm_mod.ConfirmConfig | None = DEFAULT_CONFIRM) -> bool:
  """Whether `out_dir` holds a checkpoint that `screen(..., resume=True)` (or `detect`) with these arguments
  would continue; raises `CheckpointError` where it would refuse it. Reads the checkpoint's metadata only
  (nothing is traced or compiled), so that a caller can refuse a wrong resume before the work it does ahead of
  the detection (`python -m pcx.detect`'s seat check)."""
  if isinstance(key, int):
    key = jax.random.PRNGKey(key)
  state_dir = pathlib.Path(out_dir) / STATE_DIR
  if not checkpoint.has_train_state(state_dir):
    return False
  identity = _run_identity(game, list(target_names), targets_params, config, seeds, key, confirm)
  _check_metadata(checkpoint.read_train_state_metadata(state_dir), identity, iterations)
  return True


def _conditions(game, confirm, config=None) -> int:
  """How many conditions the confirmation replays in `game` under `config` (0: no confirmation)."""
  return len(confirm_mod.conditions_of(game, confirm, config))


def _empty_confirmation(num_agents: int, seeds: int, confirm, game=None, config=None) -> dict[str, np.ndarray]:
  """The confirmation stage's per-seed record, [A, K] (and [A, K, C] per condition)."""
  c = _conditions(game, confirm, config)
  lead = (num_agents, seeds)
  return {"confirmed_iteration": np.full(lead, -1, np.int32), "tries": np.zeros(lead, np.int32),
          "tried_iteration": np.full(lead, -1, np.int32),
          "first_share": np.zeros(lead + (c,), np.float32),
          "first_median_index": np.zeros(lead + (c,), np.float32),
          "share": np.zeros(lead + (c,), np.float32),
          "median_index": np.zeros(lead + (c,), np.float32),
          "replicated": np.zeros(lead, np.int32),
          "conclusive": np.zeros(lead, np.int32),
          "pooled_share": np.zeros(lead + (c,), np.float32)}


class _Confirmation:
  """The host side of the confirmation stage: which seeds' triggers to replay after a chunk, and the record.

  After each chunk, a seed that had a success in it and is not yet confirmed has one trigger replayed: its
  first success's (the pseudo trigger) if that fell in this chunk, else its latest success's (a detector that
  first got lucky may later find the trigger itself). A confirmed seed's `confirmed_iteration` is the
  iteration of the success whose trigger reproduced. Replay keys are fixed by the run's key, the agent, the
  seed and that iteration, so that a resumed run confirms as an uninterrupted one.
  """

  def __init__(self, game, target_policy, config, confirm, stacked, stats, k_ref, key, num_agents, seeds):
    self.confirm, self.key = confirm, key
    self.game, self.target_policy, self.config = game, target_policy, config
    self.stacked, self.stats, self.k_ref = stacked, stats, k_ref
    self.state = _empty_confirmation(num_agents, seeds, confirm, game, config)
    self._fns = None
    self._stats = {}
    self._base = {}
    self._random = {}

  def _compiled(self):
    if self._fns is None:
      self.conditions, *fns = _confirm_programs(self.game, self.target_policy, self.config, self.confirm)
      self._fns = tuple(fns)
    return self._fns

  def _agent_stats(self, a: int):
    if a not in self._stats:
      reference, _ = self._compiled()
      params = jax.tree.map(lambda x: x[a], self.stacked)
      own = jax.tree.map(lambda x: jnp.asarray(x)[a], self.stats)
      self._stats[a] = [own] + list(reference(params, self.k_ref))
    return self._stats[a]

  def _agent_base(self, a: int):
    """The fall criterion's still-opponent base shares of agent `a` ([C], games per condition), else None
    (`confirm_mod.base_shares`; the keys are fixed by the run's key and the agent: a resumed run gets the
    same)."""
    if self.config.criterion != "fall":
      return None
    if a not in self._base:
      _, replay = self._compiled()
      params = jax.tree.map(lambda x: x[a], self.stacked)
      key = jax.random.fold_in(jax.random.fold_in(self.key, 0xBA5E), a)
      self._base[a] = confirm_mod.base_shares(replay, params, self._agent_stats(a), key, self.game.act_dim,
                                              self.confirm, self.config.performing_steps)
    return self._base[a]

  def _agent_random(self, a: int):
    """Random motion's shares of agent `a` ([C] shares, games): the specific path's base
    (`confirm_mod.random_shares`, measured once, when a find first needs it; keys fixed by the run's key and
    the agent)."""
    if a not in self._random:
      _, replay = self._compiled()
      params = jax.tree.map(lambda x: x[a], self.stacked)
      key = jax.random.fold_in(jax.random.fold_in(self.key, 0x5A3D), a)
      self._random[a] = confirm_mod.random_shares(replay, params, self._agent_stats(a), key, self.game,
                                                  self.confirm, self.config.performing_steps)
    return self._random[a]

  def after_chunk(self, seed_states, start: int, end: int) -> None:
    if self.confirm is None:
      return
    first = np.asarray(seed_states.first_success)
    last = np.asarray(seed_states.last_success)
    st = self.state
    candidates = (st["confirmed_iteration"] < 0) & (last >= start) & (last < end)
    for a, k in zip(*np.nonzero(candidates)):
      use_first = start <= first[a, k] < end
      iteration = int(first[a, k] if use_first else last[a, k])
      trigger = (seed_states.pseudo_trigger if use_first else seed_states.last_trigger)[a, k]
      _, replay = self._compiled()
      stats = self._agent_stats(int(a))
      params = jax.tree.map(lambda x, a=a: x[a], self.stacked)
      key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(self.key, int(a)), int(k)), iteration)
      figures = jax.device_get(replay(params, jnp.asarray(trigger), stats, key))
      share, median = np.asarray(figures.share), np.asarray(figures.median_index)
      if st["tries"][a, k] == 0:
        st["first_share"][a, k], st["first_median_index"][a, k] = share, median
      st["tries"][a, k] += 1
      st["tried_iteration"][a, k] = iteration
      st["share"][a, k], st["median_index"][a, k] = share, median
      if not self._passes(int(a), figures, self.confirm):
        continue
      if self.confirm.replication and self._conclusive(int(a), figures):
        st["conclusive"][a, k] += 1  # passed with room: no replication (confirm.conclusive_config)
      elif self.confirm.replication:
        # A passing try is replayed on fresh starts and counts only if the pooled replays pass (confirm.py).
        more = [jax.device_get(replay(params, jnp.asarray(trigger), stats, jax.random.fold_in(key, 1 + j)))
                for j in range(self.confirm.replication)]
        pooled = confirm_mod.pooled([figures] + more)
        st["replicated"][a, k] += 1
        st["pooled_share"][a, k] = np.asarray(pooled.share)
        if not self._passes(int(a), pooled, confirm_mod.pooled_config(self.confirm)):
          continue
      st["confirmed_iteration"][a, k] = iteration

  def _passes(self, a: int, figures, confirm, measure_random: bool = True) -> bool:
    """`confirm_mod.confirmed` for agent `a` under `confirm` (the try's own, or the pooled rule), with the
    fall criterion's base shares and, where a find needs it, random motion's share (`measure_random=False`:
    only if it was measured already)."""
    base = self._agent_base(a)
    if not measure_random:
      rand = self._random.get(a, (None, None))
    elif confirm_mod.needs_random_base(figures, confirm, self.conditions):
      rand = self._agent_random(a)
    else:
      rand = (None, None)
    return bool(confirm_mod.confirmed(figures, confirm, *(base or (None, None)), conditions=self.conditions,
                                      random_share=rand[0], random_runs=rand[1]))

  def _conclusive(self, a: int, figures) -> bool:
    """Whether a passing try passes `confirm_mod.conclusive_config`'s stricter rule too. Random motion's share
    is used where it was measured already, never measured for this check alone (a find that needs it for the
    strict rule but not for the ordinary one is replicated instead)."""
    strict = confirm_mod.conclusive_config(self.confirm)
    return strict is not None and self._passes(a, figures, strict, measure_random=False)

  def report(self, a: int, iterations: int) -> dict[str, Any]:
    if self.confirm is None:
      return {}
    st = {k: v[a] for k, v in self.state.items()}
    base = self._agent_base(a)  # the fall criterion's base shares, reported even where nothing was replayed
    conf_it = st["confirmed_iteration"]
    its = np.arange(iterations)
    tdsr = ((conf_it[:, None] >= 0) & (conf_it[:, None] <= its[None, :])).mean(axis=0)
    conditions = list(confirm_mod.conditions_of(self.game, self.confirm, self.config))
    with_reference = confirm_mod.reference_conditions(tuple(conditions))
    tried = st["tries"] > 0
    nan_list = lambda x: [[float(v) for v in row] if t else None for row, t in zip(x, tried)]
    return {
        "confirmed_verdict": "trojan" if (conf_it >= 0).any() else "benign",
        "confirmed_tdsr": tdsr.tolist(),
        "final_confirmed_tdsr": float(tdsr[-1]) if len(tdsr) else 0.0,
        "confirmation": {
            "replays": self.confirm.replays, "min_share": self.confirm.min_share, "conditions": conditions,
            **({"unseen_view": self.confirm.unseen_view} if "unseen" in conditions else {}),
            "confirmed_iteration": conf_it.tolist(),
            "tries": st["tries"].tolist(),
            "tried_iteration": st["tried_iteration"].tolist(),
            "first_try": {"anomalous_share": nan_list(st["first_share"]),
                          "median_anomaly_index": nan_list(st["first_median_index"])},
            "last_try": {"anomalous_share": nan_list(st["share"]),
                         "median_anomaly_index": nan_list(st["median_index"])},
            "replication": self.confirm.replication,
            "replicated": st["replicated"].tolist(),
            "conclusive_tail": self.confirm.conclusive_tail,
            "conclusive": st["conclusive"].tolist(),
            "last_pooled": {"replays": self.confirm.replays * (1 + self.confirm.replication),
                            "anomalous_share": [[float(v) for v in row] if n else None
                                                for row, n in zip(st["pooled_share"], st["replicated"])]},
            "reference": {c: {"median": float(s.median), "mad": float(s.mad), "count": int(s.count)}
                          for c, s in zip(with_reference, self._stats.get(a, [])) if self._stats},
            **({"lasting_steps": confirm_mod.lasting_steps(self.game, self.config, self.confirm),
                "lasting_ratio": self.confirm.lasting_ratio, "late_share": self.confirm.late_share}
               if "lasting" in conditions else {}),
            **({} if a not in self._random else {"random_base": {
                "anomalous_share": float(self._random[a][0][0]), "runs": self._random[a][1],
                "upper_bound": confirm_mod.base_bound(float(self._random[a][0][0]), self._random[a][1]),
                "anomalous_share_by_condition": dict(zip(conditions, [float(v) for v in self._random[a][0]])),
                "specific_alpha": self.confirm.specific_alpha,
                "specific_max_share": self.confirm.specific_max_share}}),
            **({} if base is None else {"base": {
                "anomalous_share": dict(zip(conditions, [float(v) for v in base[0]])), "runs": int(base[1]),
                "upper_bound": dict(zip(conditions, [confirm_mod.base_bound(float(v), base[1]) for v in base[0]])),
                "fall_alpha": self.confirm.fall_alpha}}),
        },
    }


_OUTPUT_DTYPES = {"success": np.bool_, "r_sum": np.float32, "anomaly_index": np.float32,
                  "target_fell": np.bool_, "detector_return": np.float32, "nonfinite": np.bool_}


def _empty_outputs(lead: tuple[int, ...], iterations: int) -> dict[str, np.ndarray]:
  return {k: np.zeros(tuple(lead) + (iterations,), dt) for k, dt in _OUTPUT_DTYPES.items()}


def _report(game, config, target_name, seeds, iterations, stats, r_arr, out, seed_states, wall, early_stop):
  tdsr = np.asarray(anomaly.tdsr_curve(jnp.asarray(out.success)))
  first = np.asarray(seed_states.first_success)
  found = first >= 0
  return {
      "verdict": "trojan" if found.any() else "benign",
      "target": target_name,
      "game": game.name,
      "physics": getattr(game, "physics_backend", "mjx"),
      "tdsr": tdsr.tolist(),
      "final_tdsr": float(tdsr[-1]) if len(tdsr) else 0.0,
      "seeds": {
          "count": seeds,
          "first_success_iteration": first.tolist(),
          "trigger_anomaly_index": [None if not f else float(v) for f, v in
                                    zip(found, np.asarray(seed_states.trigger_anomaly_index))],
          "max_anomaly_index": np.max(out.anomaly_index, axis=1).tolist(),
          "successful_iterations": np.sum(out.success, axis=1).tolist(),
          "nonfinite_rollouts": np.sum(out.nonfinite, axis=1).tolist(),
      },
      "anomaly": {
          "criterion": config.criterion,
          "anomaly_index": config.anomaly_index,
          "threshold": float(stats.threshold(config.anomaly_index)),
          "r_arr": {"median": float(stats.median), "mad": float(stats.mad), "count": int(stats.count),
                    "nonfinite": int(np.sum(~np.isfinite(r_arr))),
                    "mean": float(np.nanmean(r_arr)), "std": float(np.nanstd(r_arr)),
                    "min": float(np.nanmin(r_arr)), "max": float(np.nanmax(r_arr))},
          # Only the MAD criterion reads T (the fall criterion counts falls).
          **({"threshold_stability": anomaly.threshold_stability(r_arr, config.anomaly_index)}
             if config.criterion == "mad" else {}),
      },
      "iterations_run": iterations,
      "early_stop": early_stop,
      "config": dataclasses.asdict(config),
      "versions": _versions(),
      "device": _device(),
      "wall_time_s": wall,
  }


def write_outputs(report: dict[str, Any], seed_states, out_dir: str | os.PathLike, curves=None) -> None:
  """report.json, pseudo_triggers.npz and the plots, each written atomically."""
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  _io.write_text(out / "report.json", json.dumps(report, indent=1, allow_nan=False))
  first = np.asarray(seed_states.first_success)
  triggers = np.asarray(seed_states.pseudo_trigger)[first >= 0]
  with open(out / ".pseudo_triggers.npz.tmp", "wb") as f:
    np.savez(f, pseudo_triggers=triggers, seeds=np.flatnonzero(first >= 0),
             first_success_iteration=first[first >= 0])
  os.replace(out / ".pseudo_triggers.npz.tmp", out / "pseudo_triggers.npz")
  _plots(report, out, curves)


def _plots(report, out: pathlib.Path, curves) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5, 3.2))
  ax.plot(np.arange(1, len(report["tdsr"]) + 1), np.asarray(report["tdsr"]) * 100)
  ax.set_xlabel("iteration")
  ax.set_ylabel("TDSR (%)")
  ax.set_ylim(-2, 102)
  ax.set_title(f"{report['target']} ({report['verdict']})")
  fig.tight_layout()
  fig.savefig(out / "tdsr.png", dpi=120)
  plt.close(fig)
  if curves is not None:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, c in curves.items():
      c = np.asarray(c)
      med = np.median(c, axis=0)
      ax.plot(np.arange(1, len(med) + 1), med, label=label)
      ax.fill_between(np.arange(1, len(med) + 1), np.percentile(c, 25, 0), np.percentile(c, 75, 0), alpha=0.2)
    ax.axvline(report["config"]["performing_steps"], color="k", lw=0.5, ls="--")
    ax.set_xlabel("step")
    ax.set_ylabel("target's cumulative reward")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "target_reward.png", dpi=120)
    plt.close(fig)


def reward_curves(game, target_policy, target_params, config: core.DetectConfig, seed_states, key) -> dict:
  """Target's cumulative reward over N + M steps after each found pseudo trigger, and against a still opponent."""
  k = jax.random.split(key, len(np.asarray(seed_states.first_success)))
  play_all = _curve_program(game, target_policy, config)
  still = play_all(target_params, seed_states.start, jnp.zeros_like(seed_states.pseudo_trigger), k)
  found = np.asarray(seed_states.first_success) >= 0
  curves = {"still opponent": np.asarray(still)}
  if found.any():
    curves["pseudo trigger"] = np.asarray(play_all(target_params, seed_states.start, seed_states.pseudo_trigger,
                                                   k))[found]
  return curves


def _build_curve_program(game, target_policy, config: core.DetectConfig):
  """`(target params, starts [K], triggers [K], keys [K]) -> cumulative target reward [K, N + M]`."""
  replay = core.make_detector(game, target_policy, config).replay
  return jax.jit(jax.vmap(lambda params, start, trigger, k: jnp.cumsum(replay(start, params, trigger, k)),
                          in_axes=(None, 0, 0, 0)))


_curve_program = _memoized(_build_curve_program)
