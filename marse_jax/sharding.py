"""Spreading a batch of rollouts over every local device (the CPU's cores, or a host's GPUs).

JAX sees one CPU device unless told otherwise; ``use_all_cpu_cores()`` (called by the CLIs before
JAX is imported) asks XLA for one host device per core, so that a batch sharded on its leading axis
runs its shards on separate threads. On a GPU host the flag is harmless and the GPUs are the
devices. ``shard_batch`` is a sharding constraint on the leading (batch) axis of a pytree, used
inside jitted functions; with a batch not divisible by the device count it leaves placement to XLA.
"""
from __future__ import annotations

import os

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def use_all_cpu_cores(n: int | None = None) -> None:
    """Set ``--xla_force_host_platform_device_count`` (before the first JAX computation) unless
    XLA_FLAGS already sets it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    n = n or os.cpu_count() or 1
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()


def batch_mesh(devices=None) -> Mesh:
    import numpy as np

    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("batch",))


def shard_batch(tree, mesh: Mesh | None = None):
    """Constrain every leaf's leading axis to be split over the mesh's devices."""
    mesh = mesh or batch_mesh()
    n_dev = mesh.devices.size
    leaves = jax.tree.leaves(tree)
    if n_dev == 1 or not leaves or any(x.ndim == 0 or x.shape[0] % n_dev for x in leaves):
        return tree
    return jax.lax.with_sharding_constraint(tree, NamedSharding(mesh, PartitionSpec("batch")))
