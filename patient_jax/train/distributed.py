"""Devices and processes for training: `jax.distributed` set-up and the data mesh
(`patient_jax.devices`, shared with serving), and each process's part of the global batch.

Letters: B global batch, b a process's part of it (B / processes).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from patient_jax.devices import initialize_distributed, make_mesh
from patient_jax.train.config import TrainConfig

__all__ = ["initialize_distributed", "make_mesh", "local_range", "global_batch"]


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
