"""Spreading a detection's batch of (agent, seed) runs over every local device (and over hosts).

The seeds of a detection are independent programs, vmapped: sharding their axis over a one-axis device mesh
(`jax.sharding`, no pmap) lets XLA's SPMD partitioner run each device's share of the seeds with no
communication inside an iteration. The jitted functions do not change; only where their inputs live does.
Agents' params and the MAD statistics are replicated.

Several hosts: start the same command on every host after `jax.distributed.initialize()` (pcx.detect's
`--distributed`, which reads the coordinator address, process count and index from the environment as JAX
documents: JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID, or a cluster's own variables);
`jax.devices()` then lists every host's devices and the mesh spans them all.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "seeds"


def seed_mesh(num_devices: int | None = None) -> Mesh:
  """A one-axis mesh named `seeds` over the first `num_devices` devices (None: all of them)."""
  devices = jax.devices()
  if num_devices is not None:
    if not 1 <= num_devices <= len(devices):
      raise ValueError(f"num_devices must be in [1, {len(devices)}], got {num_devices}")
    devices = devices[:num_devices]
  return Mesh(np.asarray(devices), (AXIS,))


def usable_devices(seeds: int, mesh: Mesh) -> int:
  """The largest device count <= the mesh's that divides `seeds` (shards must be equal)."""
  n = mesh.devices.size
  while seeds % n:
    n -= 1
  return n


def place(tree: Any, mesh: Mesh, seed_axis: int) -> Any:
  """`tree` with axis `seed_axis` of every leaf split over the mesh (leaves without it are replicated)."""

  def one(x):
    x = jax.numpy.asarray(x)
    if x.ndim <= seed_axis:
      return jax.device_put(x, NamedSharding(mesh, PartitionSpec()))
    spec = [None] * x.ndim
    spec[seed_axis] = AXIS
    return jax.device_put(x, NamedSharding(mesh, PartitionSpec(*spec)))

  return jax.tree.map(one, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """`tree` replicated on every device of the mesh."""
  return jax.tree.map(lambda x: jax.device_put(jax.numpy.asarray(x), NamedSharding(mesh, PartitionSpec())), tree)
