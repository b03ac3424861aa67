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


# XLA:CPU's newer fusion emitters compile the scalar Newton-Euler graphs (and, worse, their
# reverse-mode transposes) into loop fusions that recompute shared subexpressions: measured on one
# core, float64, benchmarks/grad.py at 1 s: value_and_grad 0.66 s with them, 0.35 s without;
# one Euler plant step's VJP 282 us vs 23 us; the closed-loop forward step 16.2 us vs 13.3 us.
# MJX's programs show the same. A process-wide XLA setting, so it is set by the commands
# (CLIs, benchmarks, the test suite), never when the library is imported.
CPU_CODEGEN_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def cpu_codegen_flags() -> bool:
    """Add :data:`CPU_CODEGEN_FLAGS` to XLA_FLAGS (before the first JAX computation) unless
    XLA_FLAGS already names them; returns False (and changes nothing) once a backend is up, or
    on a jaxlib whose XLA no longer has the flag (0.11: the GPU machine's)."""
    import jaxlib
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    if tuple(int(x) for x in jaxlib.__version__.split(".")[:2]) >= (0, 11):
        return False  # the XLA of jaxlib 0.11 has no such flag (an unknown XLA flag is fatal)
    flags = os.environ.get("XLA_FLAGS", "")
    for f in CPU_CODEGEN_FLAGS:
        if f.split("=")[0] not in flags:
            flags = f"{flags} {f}".strip()
    os.environ["XLA_FLAGS"] = flags
    return True


def cpu_fusion_emitters_on() -> bool:
    """Whether computations here are compiled by XLA:CPU with its fusion emitters (the default
    backend is the CPU and XLA_FLAGS does not turn them off). Read at trace time by code whose
    fastest form depends on it (dynamics._id_primal)."""
    if jax.default_backend() != "cpu":
        return False
    return CPU_CODEGEN_FLAGS[0] not in os.environ.get("XLA_FLAGS", "")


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


def map_sharded(batch_fn, *args, consts=(), mesh: Mesh | None = None):
    """``batch_fn(consts, *args)`` for a function of a batch (leading axis of every leaf of ``args``),
    each device running it on its slice (``shard_map``: no communication inside); ``consts`` (a
    pytree) is replicated. Unlike :func:`shard_batch`, this does not leave the split to XLA's
    partitioner, which replicates what it cannot split -- the compiled model's custom calls
    (``backend="ffi"``): every device then ran the whole batch, with collectives in every step
    (measured in the compiled HLO). Pass traced values as ``consts``, not by closure (a
    closed-over array placed on the mesh clashes with shard_map's manual axes). Runs
    ``batch_fn`` unsplit on one device or when the batch does not divide evenly."""
    mesh = mesh or batch_mesh()
    n_dev = mesh.devices.size
    leaves = jax.tree.leaves(args)
    if n_dev == 1 or not leaves or any(x.ndim == 0 or x.shape[0] % n_dev for x in leaves):
        return batch_fn(consts, *args)
    spec = PartitionSpec("batch")
    return jax.shard_map(batch_fn, mesh=mesh, in_specs=(PartitionSpec(),) + (spec,) * len(args), out_specs=spec,
                         check_vma=False)(consts, *args)


def vmap_sharded(fn, *args, consts=(), mesh: Mesh | None = None):
    """``jax.vmap(lambda *a: fn(consts, *a))(*args)``, split over the devices by :func:`map_sharded`."""
    return map_sharded(lambda c, *a: jax.vmap(lambda *x: fn(c, *x))(*a), *args, consts=consts, mesh=mesh)
