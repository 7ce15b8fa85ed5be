"""Process setup for the commands: a persistent compilation cache, and a CPU workaround.

On CPU-only machines, XLA's CPU runtime can deadlock when a vmapped MJX step calls LAPACK (the Newton
solver's and the mass matrix's Cholesky) re-entrantly on its intra-op thread pool: every pool thread ends up
waiting for work queued behind it (seen here with jaxlib 0.10.2 on 2 cores: runs stalled with all threads
asleep). A pool of one thread cannot deadlock, so on a machine without a GPU plugin the process is pinned to
one core before JAX creates its CPU client. Set PCX_CPU_PIN=0 to keep all cores.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib


def _has_gpu_plugin() -> bool:
  return any(importlib.util.find_spec(name) is not None
             for name in ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin"))


def pin_cpu_if_needed() -> bool:
  """Pin this process (and its children) to one core on a CPU-only machine; True if it did."""
  if os.environ.get("PCX_CPU_PIN", "1") == "0" or _has_gpu_plugin() or not hasattr(os, "sched_setaffinity"):
    return False
  cores = sorted(os.sched_getaffinity(0))
  if len(cores) > 1:  # spread concurrent pcx processes over the cores (children inherit the parent's core)
    os.sched_setaffinity(0, {cores[os.getpid() % len(cores)]})
  return True


def enable_compilation_cache() -> str:
  """Use $JAX_COMPILATION_CACHE_DIR, else ~/.cache/pcx/jax; returns the folder."""
  import jax

  path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(pathlib.Path.home() / ".cache" / "pcx" / "jax")
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return path


def setup() -> None:
  pin_cpu_if_needed()
  enable_compilation_cache()
