"""The patient finder's box errors on the validation split (`patient_jax.evaluate.finder`).

    python experiments/measure_finder.py --data out/v2/slp_shipped --out out/v2/finder

Writes `finder_errors.json` (its `jitter` is what `--set crop_jitter=.../finder_errors.json`
draws the keypoint detectors' training crops from), `finder_errors.csv` and `REPORT.md`.
"""

import sys

from patient_jax.evaluate.finder import main

if __name__ == "__main__":
    sys.exit(main())
