"""The paper's keypoint and mesh tables from the trained runs (`patient_jax.evaluate.paper`).

    python experiments/evaluate.py --runs out/runs --data out/slp --out out/eval

`--runs` holds the runs of the training scripts (rgb/, depth/, fusion/, optionally
regressor/, regressor_noaug/ and table3/scarce_<n>/); `--data` an SLP-layout root (real SLP,
or `patient-jax synth-slp` output: then every figure is on synthetic data and the tables say
so). What is written: `patient_jax/evaluate/paper.py`'s docstring.
"""

import sys

from patient_jax.evaluate.paper import main

if __name__ == "__main__":
    sys.exit(main())
