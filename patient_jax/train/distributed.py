"""Devices and processes: `jax.distributed` set-up, the data mesh, and each process's part
of the global batch.

Letters: B global batch, b a process's part of it (B / processes).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from patient_jax.train.config import TrainConfig

__all__ = ["initialize_distributed", "make_mesh", "local_range", "global_batch"]


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
    """`jax.distributed.initialize` from the arguments or the environment
    (`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`; or whatever jax
    detects itself, e.g. SLURM, when only `PATIENT_JAX_DISTRIBUTED=1` is set). Returns
    whether it initialised. On the CPU the collectives go through gloo."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    auto = os.environ.get("PATIENT_JAX_DISTRIBUTED") == "1"
    if coordinator is None and not auto:
        return False
    if coordinator is not None and (num_processes is None or process_id is None):
        raise ValueError("distributed training needs the coordinator address, the process count and this "
                         "process's id (--coordinator, --num-processes, --process-id, or JAX_COORDINATOR_ADDRESS, "
                         "JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    if num_processes is not None and not 0 <= (process_id or 0) < num_processes:
        raise ValueError(f"process id {process_id} must be in [0, {num_processes})")
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - option absent in some jax builds; GPUs do not need it
        pass
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis `data` over `devices` (default: every device of every process)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("data",))


def local_range(cfg: TrainConfig, mesh: Mesh) -> tuple[int, int]:
    """The rows `[lo, hi)` of the global batch this process makes (checks the batch divides)."""
    n = mesh.devices.size
    if cfg.batch_size % n:
        raise ValueError(f"the global batch size {cfg.batch_size} must divide by the device count {n}")
    procs = jax.process_count()
    if cfg.batch_size % procs:
        raise ValueError(f"the global batch size {cfg.batch_size} must divide by the process count {procs}")
    b = cfg.batch_size // procs
    return jax.process_index() * b, (jax.process_index() + 1) * b


def global_batch(local: dict, mesh: Mesh, global_size: int) -> dict:
    """This process's part of a batch -> global arrays sharded along `data`."""
    sh = NamedSharding(mesh, P("data"))

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_process_local_data(sh, x, (global_size,) + x.shape[1:])
    return jax.tree.map(put, local)
