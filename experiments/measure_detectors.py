"""The detectors' fused errors and confidences on the validation split (`patient_jax.evaluate.detector_errors`).

    python experiments/measure_detectors.py --runs out/v2/runs/shipped --data out/v2/slp_shipped --out out/v2/detector_errors

`--runs` holds `rgb/`, `depth/` and `fusion/` runs. Writes `detector_errors.npz` (what
`--set noise_from=.../detector_errors.npz` draws the mesh regressor's input noise from),
`detector_errors.json` and `REPORT.md`.
"""

import sys

from patient_jax.evaluate.detector_errors import main

if __name__ == "__main__":
    sys.exit(main())
