"""Devices and processes shared by training and serving: `jax.distributed` set-up and the
1-D `data` mesh (`patient_jax.train.distributed` adds the training loop's batch split;
`patient_jax.serve` shards `predict-all`'s batches over it)."""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh

__all__ = ["initialize_distributed", "make_mesh"]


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
