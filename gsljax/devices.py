"""Device placement: a batch split over every device (training, evaluation, the demo), and several processes.

One process with several devices, or several processes (``python -m gsljax.train --distributed``, one per
host), run the same SPMD update: the environment batch is sharded along its leading axis, parameters and
keys are replicated, so the batch means in the loss (hence the gradients) become cross-device reductions.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np


def shard(runner, num_envs: int):
    """Places ``runner``'s environment batch over all devices (data parallel); parameters and keys
    replicated. One device: returned unchanged.

    Raises:
        ValueError: ``num_envs`` does not split evenly over the devices.
    """
    devices = jax.devices()
    if len(devices) == 1:
        return runner
    if num_envs % len(devices):
        raise ValueError(f"TrainConfig.num_envs: {num_envs} does not split over {len(devices)} devices")
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    # The mesh the update's shard_map regions use (one process), so the update returns the runner placed
    # exactly as it took it and its second call does not compile again.
    mesh = batch_mesh(num_envs) if jax.process_count() == 1 else Mesh(np.array(devices), ("batch",))
    batch, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    env_state, obs = jax.device_put((runner.env_state, runner.obs), batch)
    ts, key, update = jax.device_put((runner.train_state, runner.key, runner.update), repl)
    return runner.replace(train_state=ts, env_state=env_state, obs=obs, key=key, update=update)


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    try:
        return None if value in (None, "") else int(value)
    except ValueError:
        raise ValueError(f"--distributed: ${name} must be an integer, got {value!r}") from None


def process_settings(coordinator: str | None, num_processes: int | None, process_id: int | None) -> tuple:
    """``(coordinator, num_processes, process_id)`` from the flags, else from ``$JAX_COORDINATOR_ADDRESS``,
    ``$JAX_NUM_PROCESSES`` and ``$JAX_PROCESS_ID`` (JAX reads none of them itself); ``None`` where neither
    says (``jax.distributed`` then auto-detects, e.g. under SLURM).

    Raises:
        ValueError: a non-integer variable, or a process id outside ``[0, num_processes)``.
    """
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    num_processes = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    if num_processes is not None and not 0 <= (process_id or 0) < num_processes:
        raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    return coordinator, num_processes, process_id


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """``jax.distributed.initialize`` with CPU processes talking over gloo (GPUs use NCCL); call it
    before anything touches a device."""
    if "JAX_CPU_COLLECTIVES_IMPLEMENTATION" not in os.environ:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id)


CPU_DEVICES_VAR = "GSLJAX_CPU_DEVICES"


def use_cpu_cores(batch: int | None = None) -> int | None:
    """Lets JAX see one CPU device per core (``jax_num_cpu_devices``), so that :func:`shard_batch` can run a
    batch on every core (XLA runs one CPU program on about one core). For the CLIs, before anything touches
    a device; ``$GSLJAX_CPU_DEVICES`` sets the number (``1``: as JAX's default). Left as it is when the user
    already chose (``JAX_NUM_CPU_DEVICES`` or ``--xla_force_host_platform_device_count``) or JAX has already
    started. ``batch``: a batch that must split evenly (the trainer's ``num_envs``): the most devices up to
    the core count that divide it. Returns the number set, or ``None``.

    Raises:
        ValueError: ``$GSLJAX_CPU_DEVICES`` is not an integer >= 1.
    """
    value = os.environ.get(CPU_DEVICES_VAR)
    if value not in (None, ""):
        try:
            count = int(value)
        except ValueError:
            count = 0
        if count < 1:
            raise ValueError(f"${CPU_DEVICES_VAR}: must be an integer >= 1, got {value!r}")
    elif "JAX_NUM_CPU_DEVICES" in os.environ or "force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    else:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if batch is not None:
        count = _largest_divisor(batch, count)
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # JAX already runs (e.g. a CLI's main() called from a script): keep its devices
        return None
    return count


def _largest_divisor(n: int, limit: int) -> int:
    """The largest ``d <= limit`` that divides ``n`` (every ``d`` divides 0)."""
    return max(d for d in range(1, limit + 1) if n % d == 0)


def batch_mesh(n: int):
    """A 1-D mesh (axis ``"batch"``) of the most local devices that split a batch of ``n`` evenly; ``None``
    where that is one device (or the run spans several processes, which shard through ``jax.sharding``)."""
    local = jax.local_devices()
    count = _largest_divisor(n, len(local))
    if count == 1 or jax.process_count() > 1:
        return None
    from jax.sharding import Mesh

    return Mesh(np.array(local[:count]), ("batch",))


def shard_batch(tree, size: int | None = None):
    """``tree`` placed over this process's devices: leaves whose leading axis is the batch (``size``, default
    the first leaf's) split along it over the most devices that divide it evenly, the others replicated.
    One device (or a batch no device count divides): returned unchanged. Results do not depend on it;
    putting a tree already placed so is free."""
    leaves = jax.tree.leaves(tree)
    n = leaves[0].shape[0] if size is None and leaves else size
    mesh = batch_mesh(n) if leaves else None
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    batch, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, batch if jnp.ndim(x) and x.shape[0] == n else repl), tree)


def vmap(fn, in_axes=0):
    """``jax.vmap(fn, in_axes)`` run on every device at once, each on its own slice of the batch.

    Where :func:`shard_batch` would split the batch (several local devices dividing it), the vmapped
    ``fn`` runs under ``jax.shard_map`` (:func:`per_device`). XLA's automatic partitioning of the plain
    ``vmap`` instead gathers whole batches for the environment's batch-wide steps (``batching.where_apply``
    sorts the rows that need a branch), which made two devices slower than one
    (benchmarks/history/2026-12-22-results-log.md "Devices").
    Results equal ``jax.vmap(fn, in_axes)`` row for row. One device: ``jax.vmap`` itself.

    Args:
        fn: a per-example function; every output gets the batch axis (as under ``jax.vmap``).
        in_axes: ``0`` (every argument batched along its leading axis) or a tuple of ``0`` / ``None``
            per positional argument (``None``: shared by every row, replicated).
    """
    return per_device(jax.vmap(fn, in_axes=in_axes), in_axes)


def per_device(fn, in_axes=0):
    """``fn``, a function of whole batches (leading axis of the arguments with ``in_axes`` 0, and of every
    output), run on every device at once on its own rows: ``jax.shard_map`` over :func:`batch_mesh`, with
    no cross-device operation, so ``fn`` must treat rows independently. One device: ``fn`` itself.

    Args:
        fn: batch function; every output leads with the batch axis.
        in_axes: ``0`` (every argument batched) or a tuple of ``0`` / ``None`` per positional argument.
    """

    def run(*args):
        axes = (in_axes,) * len(args) if not isinstance(in_axes, tuple) else in_axes
        if any(a not in (0, None) for a in axes) or len(axes) != len(args):
            raise ValueError(f"devices: in_axes must be 0 or a tuple of 0/None per argument, got {in_axes!r}")
        leaves = [x for a, arg in zip(axes, args, strict=True) if a == 0 for x in jax.tree.leaves(arg)]
        mesh = batch_mesh(leaves[0].shape[0]) if leaves else None
        if mesh is None:
            return fn(*args)
        from jax.sharding import PartitionSpec

        specs = tuple(PartitionSpec("batch") if a == 0 else PartitionSpec() for a in axes)
        # check_vma off: the environment's scans and loops carry per-device values that start replicated.
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("batch"), check_vma=False)(*args)

    return run


def replicate(tree, size: int):
    """``tree`` replicated over the devices :func:`shard_batch` splits a batch of ``size`` over."""
    mesh = batch_mesh(size)
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
