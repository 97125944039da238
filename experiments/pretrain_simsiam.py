"""SimSiam pretraining of the depth backbone on unlabeled depth images.

    python experiments/pretrain_simsiam.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.simsiam` (its docstring
says what it trains and evaluates); `python -m patient_jax.train simsiam ...` is the same run.
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("simsiam"))
