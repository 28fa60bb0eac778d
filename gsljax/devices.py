"""Device placement for training: the environment batch split over every device, and several processes.

One process with several devices, or several processes (``python -m gsljax.train --distributed``, one per
host), run the same SPMD update: the environment batch is sharded along its leading axis, parameters and
keys are replicated, so the batch means in the loss (hence the gradients) become cross-device reductions.
"""

from __future__ import annotations

import os

import jax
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
