"""Seeds sharded over several devices (pcx.detect.shard): the same report as on one device.

Runs tests/detect/shard_check.py in a subprocess with two fake CPU devices
(`--xla_force_host_platform_device_count=2`, which must be set before JAX starts), on a toy game. The MJX game
is left out here: with two fake devices on this 2-core machine, the XLA CPU runtime hung in an eager op of the
ant game's state (`shard_check.py --ants` runs it where it does not)."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from pcx.detect import shard


def test_place_splits_the_seed_axis_and_replicates_the_rest():
  mesh = shard.seed_mesh()
  tree = {"a": np.zeros((2, 4, 3)), "b": np.float32(1.0)}
  placed = shard.place(tree, mesh, seed_axis=1)
  assert placed["a"].shape == (2, 4, 3) and placed["a"].sharding.spec[1] == shard.AXIS
  assert placed["b"].sharding.is_fully_replicated
  assert shard.usable_devices(6, mesh) == 1
  with pytest.raises(ValueError, match="num_devices"):
    shard.seed_mesh(len(jax.devices()) + 1)


def test_sharded_detection_equals_the_single_device_one():
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
         "PCX_CPU_PIN": os.environ.get("PCX_CPU_PIN", "1")}
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
  env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(root, ".jax_cache"))
  done = subprocess.run([sys.executable, "-m", "tests.detect.shard_check"], capture_output=True,
                        text=True, timeout=1200, env=env, cwd=root, check=False)
  assert done.returncode == 0, done.stderr[-3000:]
  line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
  r = json.loads(line[len("RESULT "):])
  assert r["toy_devices_1"] == 1 and r["toy_devices_2"] == 2
  assert all(r["toy_equal"].values()), r["toy_equal"]
