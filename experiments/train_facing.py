"""Refine's facing head: which way the head faces (front-back evidence under covers).

    python experiments/train_facing.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.facing` (its docstring
says what it trains and evaluates); `python -m patient_jax.train facing ...` is the same run.
Its `facing.npz` is what `refine` loads (`patient_jax/pretrained/facing-small.npz` ships one).
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("facing"))
