"""Process setup: a persistent compilation cache, and a CPU workaround that `import pcx` applies by itself.

The deadlock: jaxlib before 0.11 runs a batched LAPACK call (`lapack_spotrf_ffi`, the Cholesky of MJX's
Newton solver and of the mass matrix under `vmap`) through `jax::ParallelBatchMap`, which schedules chunks
of the batch on XLA's intra-op thread pool and then blocks (`BlockingCounter::Wait`) until they are done.
Called from a thread of that same pool, with the other pool threads blocked the same way or busy, the chunks
are queued behind the waiting threads and never run: the process sleeps with every thread asleep (seen here
with jaxlib 0.10.2 on 2 cores). jaxlib 0.11 builds without that fan-out (the batch runs inline on the
calling thread: `jax::ParallelBatchMap` is not in its `_lapack.so`), so there is nothing to work around.

A pool of one thread cannot deadlock, and XLA sizes its pool from the CPU affinity when the CPU client is
created; so with jaxlib < 0.11 on a machine without a GPU plugin, the process is pinned to one core (the
idlest of those it may use, over a tenth of a second: `idlest_core`) before JAX creates its client. `import
pcx` does that (the README's Python API is as safe as the commands), and the commands call `setup()` again.
PCX_CPU_PIN=0 never pins (at your own risk on jaxlib < 0.11); PCX_CPU_PIN=1 always pins; unset pins only where
the deadlock exists.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import sys
import warnings

FIXED_JAXLIB = (0, 11)
"""The first jaxlib whose LAPACK kernels run a batch inline (no `ParallelBatchMap`): no pin needed."""


def _has_gpu_plugin() -> bool:
  return any(importlib.util.find_spec(name) is not None
             for name in ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin"))


def jaxlib_version() -> tuple[int, ...] | None:
  """The installed jaxlib's (major, minor, ...) from its package metadata (jax is not imported), or None."""
  from importlib import metadata
  try:
    text = metadata.version("jaxlib")
  except metadata.PackageNotFoundError:
    return None
  parts = []
  for piece in text.split("."):
    digits = "".join(c for c in piece if c.isdigit()) if piece[:1].isdigit() else ""
    if not digits:
      break
    parts.append(int(digits))
  return tuple(parts) or None


def needs_pin() -> bool:
  """Whether this process should run XLA's CPU pool on one core (see the module's docstring)."""
  setting = os.environ.get("PCX_CPU_PIN", "")
  if setting == "0" or not hasattr(os, "sched_setaffinity"):
    return False
  if setting == "1":
    return True
  if _has_gpu_plugin():
    return False
  version = jaxlib_version()
  return version is None or version < FIXED_JAXLIB


def _cpu_client_exists() -> bool:
  bridge = sys.modules.get("jax._src.xla_bridge")
  return bool(getattr(bridge, "_backends", None))


def pin_cpu_if_needed() -> bool:
  """Pin this process (and its children) to one core where `needs_pin()`; True if it is pinned now."""
  if not needs_pin():
    return False
  cores = sorted(os.sched_getaffinity(0))
  if len(cores) > 1:
    if _cpu_client_exists():
      warnings.warn("pcx: JAX's CPU client was created before pcx could pin the process to one core; with "
                    "jaxlib < 0.11 a vmapped MJX step can deadlock on several cores. Import pcx before "
                    "running anything with JAX, or set PCX_CPU_PIN=0 to silence this.", RuntimeWarning,
                    stacklevel=3)
      return False
    # The idlest core, so that a pcx process started beside a busy one (a second detection, a test worker)
    # does not share its core; children inherit the parent's core.
    os.sched_setaffinity(0, {idlest_core(cores)})
  return True


def _idle_ticks(cores: list[int], stat: str = "/proc/stat") -> dict[int, int] | None:
  """Idle + iowait ticks per core from /proc/stat (Linux), None where it can't be read."""
  try:
    with open(stat) as f:
      lines = f.read().splitlines()
  except OSError:
    return None
  ticks = {}
  for line in lines:
    name, *fields = line.split() or [""]  # "cpuN user nice system idle iowait ..."; blank lines have none
    if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cores and len(fields) >= 5:
      ticks[int(name[3:])] = int(fields[3]) + int(fields[4])
  return ticks if len(ticks) == len(cores) else None


def idlest_core(cores: list[int], sample_s: float = 0.1) -> int:
  """Of `cores`, the one that was idle the most over `sample_s` seconds (/proc/stat); ties, and machines
  without /proc/stat, go by the process id, which spreads concurrent processes over the cores.

  By the pid alone, the README snippet's test process (now in tests/detect/test_detector.py) shared the core
  of the other test worker, busy compiling, in stop 35's CI and in session 25 here: 451 s of CPU in 901 s,
  past its timeout."""
  import time

  by_pid = cores[os.getpid() % len(cores):] + cores[:os.getpid() % len(cores)]
  before = _idle_ticks(cores)
  if before is None:
    return by_pid[0]
  time.sleep(sample_s)
  after = _idle_ticks(cores)
  if after is None:
    return by_pid[0]
  return max(by_pid, key=lambda c: after[c] - before[c])  # max keeps the first of equals: the pid's order


def enable_compilation_cache() -> str:
  """Use $JAX_COMPILATION_CACHE_DIR, else ~/.cache/pcx/jax; returns the folder. Programs that compile in 1 s
  or more are kept, unless $JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise (the tests set 0, so
  that the commands they start share every program through the cache)."""
  import jax

  path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(pathlib.Path.home() / ".cache" / "pcx" / "jax")
  jax.config.update("jax_compilation_cache_dir", path)
  if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return path


def setup() -> None:
  pin_cpu_if_needed()
  enable_compilation_cache()
