"""The Python API is as safe as the commands on a CPU machine: `import pcx` pins the process to one core where
jaxlib < 0.11 would deadlock (pcx/_runtime.py), the idlest one. That the README's "bring your own agent"
snippet runs to its end in a fresh process that starts on every core is tested at the end of
tests/detect/test_detector.py, whose tests compile the snippet's programs before it runs."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from pcx import _runtime

ROOT = pathlib.Path(__file__).resolve().parents[2]
WIDEN = "import os; os.sched_setaffinity(0, range(os.cpu_count()));"
DEADLOCKS = (_runtime.jaxlib_version() or (0,)) < _runtime.FIXED_JAXLIB
"""This jaxlib has the LAPACK fan-out that deadlocks (jax::ParallelBatchMap)."""

needs_cores = pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or (os.cpu_count() or 1) < 2,
                                 reason="needs a machine with 2 cores or more")


def _env(**extra):
  env = {k: v for k, v in os.environ.items() if k != "PCX_CPU_PIN"}
  env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
  env["JAX_PLATFORMS"] = "cpu"
  return {**env, **extra}


def _cores_after(code: str, **extra) -> tuple[int, str]:
  done = subprocess.run([sys.executable, "-c", WIDEN + code + "; print(len(os.sched_getaffinity(0)))"],
                        capture_output=True, text=True, timeout=120, env=_env(**extra), cwd=ROOT, check=False)
  assert done.returncode == 0, done.stderr[-2000:]
  return int(done.stdout.split()[-1]), done.stderr


@needs_cores
def test_import_pcx_pins_exactly_where_jaxlib_deadlocks():
  cores, _ = _cores_after("import pcx")
  assert cores == (1 if DEADLOCKS else os.cpu_count()), (cores, _runtime.jaxlib_version())
  assert _cores_after("import pcx", PCX_CPU_PIN="0")[0] == os.cpu_count()
  assert _cores_after("import pcx", PCX_CPU_PIN="1")[0] == 1


@needs_cores
@pytest.mark.skipif(not DEADLOCKS, reason="jaxlib >= 0.11 needs no pin")
def test_import_pcx_after_jax_started_warns_instead_of_pinning_too_late():
  cores, err = _cores_after("import jax; jax.numpy.ones(2).block_until_ready(); import pcx")
  assert cores == os.cpu_count() and "created before pcx could pin" in err, err


def test_the_pin_takes_the_idlest_core(tmp_path, monkeypatch):
  """The core idle the most between two reads of /proc/stat; by the pid where the reads fail or tie."""
  stat = tmp_path / "stat"
  stat.write_text("cpu  10 0 10 900 5 0 0 0 0 0\ncpu0 5 0 5 400 1 0 0 0 0 0\ncpu1 5 0 5 500 4 0 0 0 0 0\n"
                  "intr 1 2 3\n\nctxt 7\n")
  assert _runtime._idle_ticks([0, 1], str(stat)) == {0: 401, 1: 504}
  assert _runtime._idle_ticks([0, 2], str(stat)) is None  # a core it does not list
  assert _runtime._idle_ticks([0], str(tmp_path / "absent")) is None
  reads = iter([{0: 100, 1: 100, 2: 100}, {0: 101, 1: 110, 2: 104}])  # core 1 idle, 0 busy
  monkeypatch.setattr(_runtime, "_idle_ticks", lambda cores: next(reads))
  assert _runtime.idlest_core([0, 1, 2], sample_s=0) == 1
  monkeypatch.setattr(_runtime, "_idle_ticks", lambda cores: None)
  monkeypatch.setattr(os, "getpid", lambda: 7)
  assert _runtime.idlest_core([0, 1, 2], sample_s=0) == 1  # 7 % 3
  reads = iter([{0: 0, 1: 0, 2: 0}, {0: 5, 1: 5, 2: 5}])
  monkeypatch.setattr(_runtime, "_idle_ticks", lambda cores: next(reads))
  assert _runtime.idlest_core([0, 1, 2], sample_s=0) == 1  # a tie: the pid's core
