"""A `PredictConfig` field chosen on the validation split (`patient_jax.evaluate.tuning`).

    python experiments/tune_predict.py --out out/tune_plane --field plane_below --values 0.05,0.1,0.2,0.3,0.5

Renders `--frames` poses of the danaLab validation subjects (81-90; `--data ROOT` reads them
instead), runs full-frame `predict` with each value, and writes `REPORT.md`, `sweep.json` and
`sweep.csv` with the value of lowest fused 2D MPJPE. Only validation subjects are accepted.
"""

import argparse
import sys

from data_synth.slp_layout import parse_subjects
from patient_jax.evaluate.tuning import run_sweep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--field", required=True, help="a PredictConfig field, e.g. plane_below")
    ap.add_argument("--values", required=True, help="comma-separated numbers")
    ap.add_argument("--weights", default="synthetic-small")
    ap.add_argument("--data", default=None, help="an SLP-layout root holding the validation subjects")
    ap.add_argument("--subjects", default="81-90")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        values = [float(v) for v in a.values.split(",")]
        report = run_sweep(a.out, a.field, values, a.weights, a.data, parse_subjects(a.subjects), a.frames, a.seed,
                           progress=not a.no_progress)
    except (ValueError, FileNotFoundError) as e:
        print(f"tune_predict: error: {e}", file=sys.stderr)
        return 2
    print(report.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
