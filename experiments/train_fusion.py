"""Attentive RGB-D fusion: the detectors frozen, the fusion classifier trained.

    python experiments/train_fusion.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.fusion` (its docstring
says what it trains and evaluates); `python -m patient_jax.train fusion ...` is the same run.
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("fusion"))
