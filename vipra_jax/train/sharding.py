"""jax.sharding for training: a Mesh over ('data', 'fsdp'), parameters sharded by a rule, batches split across
every device.

Rule (FSDP): a parameter (and the optimiser moments of the same shape) is split along its largest axis that the
'fsdp' size divides, when it has at least `min_size` elements; everything else is replicated. Batches are split on
('data', 'fsdp') together, so every device computes on a distinct slice (splitting on 'data' alone would repeat the
work on each 'fsdp' device). With fsdp = 1 this is plain data parallelism.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA, FSDP = "data", "fsdp"


def make_mesh(data: int = -1, fsdp: int = 1, devices=None) -> Mesh:
    """A ('data', 'fsdp') mesh; data = -1 takes every device not used by fsdp."""
    devices = list(jax.devices() if devices is None else devices)
    if data == -1:
        if len(devices) % fsdp:
            raise ValueError(f"mesh: {len(devices)} devices are not divisible by fsdp={fsdp}")
        data = len(devices) // fsdp
    if data * fsdp != len(devices):
        raise ValueError(f"mesh: data={data} x fsdp={fsdp} != {len(devices)} devices")
    return Mesh(np.array(devices).reshape(data, fsdp), (DATA, FSDP))


def param_spec(shape: tuple[int, ...], fsdp: int, min_size: int = 1024) -> PartitionSpec:
    if fsdp == 1 or math.prod(shape) < min_size:
        return PartitionSpec()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp == 0:
            spec = [None] * len(shape)
            spec[axis] = FSDP
            return PartitionSpec(*spec)
    return PartitionSpec()


def tree_shardings(tree, mesh: Mesh, min_size: int = 1024):
    """NamedShardings for every array leaf of `tree` (params, optimiser state, a whole TrainState)."""
    fsdp = mesh.shape[FSDP]
    return jax.tree.map(lambda x: NamedSharding(mesh, param_spec(np.shape(x), fsdp, min_size)), tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec((DATA, FSDP)))


def shard_batch(batch, mesh: Mesh):
    """Numeric arrays split on their leading axis across the mesh (which must divide the batch size)."""
    n = mesh.size
    sharding = batch_sharding(mesh)

    def put(x):
        x = np.asarray(x)
        if x.shape[0] % n:
            raise ValueError(f"batch: size {x.shape[0]} is not divisible by the {n} devices of the mesh")
        return jax.device_put(x, sharding)

    return jax.tree.map(put, batch)
