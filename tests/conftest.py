"""Tests run on the CPU with a persistent compilation cache (MJX programs take tens of seconds to compile).

Under pytest-xdist (`-n 2`, as CI runs it) each worker is pinned to a core of its own, before pcx or jax is
imported (the controller passes its own affinity on to the workers; pcx's pin would otherwise put both on
one core). Subprocesses a test starts inherit its worker's core and its compilation cache.
"""

import gc
import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def _pin_xdist_worker() -> None:
  """Worker gwN of an xdist run takes core N mod the CPU count (if this process may run there)."""
  worker = os.environ.get("PYTEST_XDIST_WORKER", "")
  if not worker.startswith("gw") or not worker[2:].isdigit() or not hasattr(os, "sched_setaffinity"):
    return
  cores = sorted(range(os.cpu_count() or 1))
  try:
    os.sched_setaffinity(0, {cores[int(worker[2:]) % len(cores)]})
  except OSError:  # a core outside this process's cpuset: keep what pcx's pin chooses
    pass


_pin_xdist_worker()

from pcx import _runtime  # noqa: E402

_runtime.pin_cpu_if_needed()  # done by `import pcx` already; XLA CPU + LAPACK can deadlock (pcx/_runtime.py)

import jax  # noqa: E402
import pytest  # noqa: E402

# The cache outlives the checkout (as the commands' own, ~/.cache/pcx/jax): a fresh clone on a machine that ran
# the tests before compiles nothing again. Programs are keyed by their HLO, not by file paths. PCX_JAX_CACHE
# names another folder (an empty one measures a cold run).
_CACHE = pathlib.Path(os.environ.get("PCX_JAX_CACHE", pathlib.Path.home() / ".cache" / "pcx" / "jax-tests"))
# Commands' main() called in-process (and their subprocesses) use the same cache, every program kept
# (pcx._runtime.setup reads both variables).
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# Under `-n 2 --dist loadfile` each worker takes a file at a time from one queue. xdist orders that queue by
# the number of tests in a file, which puts the files of few but slow tests (minutes of MJX each) last, where
# one of them runs alone on one core while the other worker has nothing left to do. Longest first instead:
# these files (each more than a minute on one CPU core on a cold compilation cache, most expensive first;
# measured in session 25 with benchmarks/pytest_timing.py, benchmarks/results/ci_timing_cpu_session25.json)
# are handed out before all others, which keep their collection order. The first is the one MJX detection of
# the scripted ant end to end; its last test, the README snippet's process, finds that file's programs in the
# persistent cache.
HEAVY_FIRST = (
    "tests/detect/test_detector.py",
    "tests/detect/test_confirm.py",
    "tests/zoo/test_shipped_trojans.py",
    "tests/envs/test_ant_games.py",
    "tests/zoo/test_shipped.py",
    "tests/envs/test_fidelity.py",
    "tests/envs/test_c_physics.py",
    "tests/attack/test_train_trojan_script.py",
    "tests/reliability/test_interruption.py",
    "tests/detect/test_screen.py",
    "tests/experiments/test_adaptive_attack.py",
    "tests/test_chain.py",
    "tests/envs/test_humanoid_games.py",
    "tests/ppo/test_adaptive_lr.py",
    "tests/experiments/test_action_space.py",
    "tests/experiments/test_recipe_ants.py",
    "tests/experiments/test_key_observation.py",
    "tests/reliability/test_nonfinite_games.py",
    "tests/experiments/test_detection.py",
)


def pytest_configure(config):
  if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order below, not by test count
    config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
  rank = {path: i for i, path in enumerate(HEAVY_FIRST)}
  items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable: files stay whole


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
  """After each test file, JAX's in-memory caches of compiled programs are dropped (a later file that needs a
  program again loads it from the persistent cache above). A worker otherwise keeps every MJX program of every
  file it ran, and the two workers and the subprocesses the tests start share 24 GiB in CI. Stop 26 lost worker
  gw1 ("node down: Not properly terminated", no Python error; the cause is not in the log) while the other
  worker ran the API snippet's subprocess (3.7 GB resident here on a cold cache); memory is the cause that can
  be bounded."""
  yield
  jax.clear_caches()
  gc.collect()
