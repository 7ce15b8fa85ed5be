"""Tests run on the CPU with a persistent compilation cache (MJX programs take tens of seconds to compile)."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from pcx import _runtime

_runtime.pin_cpu_if_needed()  # XLA CPU + LAPACK can deadlock on a multi-threaded pool (pcx/_runtime.py)

import jax

_CACHE = pathlib.Path(os.environ.get("PCX_JAX_CACHE", pathlib.Path(__file__).parent.parent / ".jax_cache"))
# Commands' main() called in-process (and their subprocesses) use the same cache (pcx._runtime.setup).
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
