"""`patient_jax.training`, the name the README documents: the training loop and its parts,
re-exported from `patient_jax.train` (the loop, checkpoints, devices). An alias for users;
nothing inside the package imports it."""

from patient_jax.infer.runs import load_checkpoint
from patient_jax.train.checkpoints import checkpoint_managers, latest_variables, restore_newest, save_checkpoint
from patient_jax.train.curves import write_curves
from patient_jax.train.distributed import global_batch, initialize_distributed, local_range, make_mesh
from patient_jax.train.loop import (DataSource, NonFiniteError, Prefetcher, Task, TrainState, create_train_state,
                                    decay_mask, make_optimizer, make_schedule, make_train_step, train)

__all__ = ["TrainState", "Task", "DataSource", "NonFiniteError", "make_optimizer", "make_schedule",
           "decay_mask", "make_mesh", "create_train_state", "make_train_step", "global_batch", "train",
           "load_checkpoint", "latest_variables", "initialize_distributed", "Prefetcher", "local_range",
           "checkpoint_managers", "save_checkpoint", "restore_newest", "write_curves"]
