"""The Python API is as safe as the commands on a CPU machine: `import pcx` pins the process to one core where
jaxlib < 0.11 would deadlock (pcx/_runtime.py), and the README's "bring your own agent" snippet runs to its end
in a fresh process that starts on every core."""

from __future__ import annotations

import json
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


@needs_cores
def test_the_readme_api_snippet_runs_to_its_end(tmp_path):
  """Under a timeout: before the import-time pin this snippet could sleep forever on a humanoid game.

  Without the confirmation's replication (3 more replay calls of every passing seed, the same compiled program:
  tests/detect/test_confirm.py tests what it decides): with it the snippet ran 824 s on an idle core with a cold
  compilation cache (about 7 minutes compiling, 7 replaying on MJX), and past this timeout in CI (stop 26)."""
  done = subprocess.run([sys.executable, str(ROOT / "tests" / "reliability" / "api_snippet.py"), str(tmp_path),
                         "--confirm-replication", "0"],
                        capture_output=True, text=True, timeout=900, env=_env(), cwd=ROOT, check=False)
  assert done.returncode == 0, done.stderr[-3000:]
  info = json.loads(done.stdout.strip().splitlines()[-1])
  assert info["cores_before"] == os.cpu_count() and info["iterations_run"] == 2, info
  assert info["cores"] == (1 if DEADLOCKS else info["cores_before"]), info
  report = json.loads((tmp_path / "x" / "report.json").read_text())
  assert report["verdict"] == "trojan" and len(report["tdsr"]) == 2  # the scripted Trojan, as the CLI finds it
