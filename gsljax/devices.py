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

    mesh = Mesh(np.array(devices), ("data",))
    batch, repl = NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())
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


def _mesh(n: int):
    """A 1-D mesh of the most local devices that split a batch of ``n`` evenly (``None``: one device)."""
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
    mesh = _mesh(n) if leaves else None
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    batch, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, batch if jnp.ndim(x) and x.shape[0] == n else repl), tree)


def replicate(tree, size: int):
    """``tree`` replicated over the devices :func:`shard_batch` splits a batch of ``size`` over."""
    mesh = _mesh(size)
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
