"""Data parallelism over devices: the batch axis of sweeps and training on a ``Mesh``.

Sweeps (``closed_loop.track_many``) place their episodes, and training (``train.fit``) its
per-step batch of windows, on a one-dimensional mesh named ``"batch"`` over all devices; the
jitted graph is the same, and XLA's SPMD partitioner splits the vmapped work and averages
the gradient across devices (the mean over a sharded batch becomes an all-reduce). With one
device nothing changes. Several hosts join with ``jax.distributed.initialize()`` before the
first computation; ``jax.devices()`` then lists every host's devices and the same code runs
on all of them (see the README).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all of them)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    return Mesh(np.asarray(devices), (AXIS,))


def padded(n: int, mesh: Mesh) -> int:
    """The smallest multiple of the mesh size that holds ``n`` items."""
    size = mesh.size
    return -(-n // size) * size


def shard_leading(tree, mesh: Mesh):
    """Place every array's leading axis across the mesh (it must divide evenly)."""
    if mesh.size == 1:
        return tree
    spec = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree.map(lambda a: jax.device_put(a, spec), tree)


def replicate(tree, mesh: Mesh):
    """Place every array of ``tree`` whole on every device of the mesh: parameters restored
    from a checkpoint are committed to one device, which a sharded call would refuse."""
    if mesh.size == 1:
        return tree
    spec = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda a: jax.device_put(a, spec), tree)


def constrain_leading(x: jax.Array, mesh: Mesh | None) -> jax.Array:
    """Inside a jitted function: ask for ``x``'s leading axis to be split across ``mesh``
    (a no-op on one device, or when the axis does not divide evenly)."""
    if mesh is None or mesh.size == 1 or x.shape[0] % mesh.size:
        return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(AXIS)))
