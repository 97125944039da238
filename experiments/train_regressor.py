"""The self-supervised mesh regressor on synthetic (heatmaps -> SMPL) pairs made on the fly.

    python experiments/train_regressor.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.regressor` (its docstring
says what it trains and evaluates); `python -m patient_jax.train regressor ...` is the same run.
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("regressor"))
