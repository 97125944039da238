"""Training: the loop (`train.loop`), checkpoints, devices and processes
(`train.distributed`), configs (`train.config`), losses, weights files, curves, the
experiments' shared command line (`train.experiment`), the k-NN probe of a backbone
(`train.probe`) and the tasks (`train.tasks`).
It sits beside `infer` (it reads the run and bundle formats there); only `app` imports it."""

from patient_jax.train.config import TrainConfig, apply_overrides, config_diff, config_to_dict
from patient_jax.train.loop import (DataSource, NonFiniteError, Task, TrainState, create_train_state, decay_mask,
                                    make_optimizer, make_schedule, make_train_step, train)

__all__ = ["DataSource", "NonFiniteError", "Task", "TrainConfig", "TrainState", "apply_overrides", "config_diff",
           "config_to_dict", "create_train_state", "decay_mask", "make_optimizer", "make_schedule",
           "make_train_step", "train"]
