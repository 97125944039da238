"""Refine's surface head: what each depth sample over the patient sees (body, cover, other).

    python experiments/train_surface.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.surface` (its docstring
says what it trains and evaluates); `python -m patient_jax.train surface ...` is the same run.
Its `surface.npz` is what `refine` loads (`patient_jax/pretrained/surface-small.npz` ships one).
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("surface"))
