"""HRNet keypoint detector (RGB or depth) on SLP-layout crops.

    python experiments/train_keypoints.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]

The config (`get_config`) and the task live in `patient_jax.train.tasks.keypoints` (its docstring
says what it trains and evaluates); `python -m patient_jax.train keypoints ...` is the same run.
"""

import sys

from patient_jax.train.experiment import main

if __name__ == "__main__":
    sys.exit(main("keypoints"))
