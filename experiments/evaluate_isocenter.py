"""CT isocentering as the paper's Table 5, and `refine` against `predict` alone (synthetic data).

    python experiments/evaluate_isocenter.py --out out/isocenter               # 40 patients, ~15 min on 2 cores
    python experiments/evaluate_isocenter.py --out out/iso_small --patients 4  # a quick look

Renders `--patients` held-out synthetic patients (danaLab-like scenes from their own seed,
`--seed`, never used for training; one pose each under the three covers, and an empty-table
frame per rig for the calibration), runs `predict` with `--weights` (default the shipped
ones) on the full frames, then `refine` (the calibrated table for its table term), and
measures both against the scenes' true meshes: the mesh errors per cover, and the
abdomen / thorax / head centre-height errors (mean, median, max in mm) beside the paper's
5.3 / 7.5 / 8.1 mm and the radiographers' 13.2 mm median. `--data ROOT` evaluates an
existing root written with empty-table frames instead (`write_slp(..., empty=True)`).

Writes to `--out`: `REPORT.md`, `metrics.json`, `frames.csv`, `views/*.png` (side views: the
table, the refined mesh, the part's slab and centre, the isocentre line, the true centre),
`calibration_subject1.json` (a `load_calibration` file).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from patient_jax.clinical.study import run_study
from patient_jax.infer.fitting import RefineConfig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--weights", default="synthetic-small")
    ap.add_argument("--patients", type=int, default=40)
    ap.add_argument("--seed", type=int, default=5150)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--steps", type=int, default=None, help="refine's steps (default RefineConfig's)")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)

    cfg = RefineConfig() if a.steps is None else RefineConfig(steps=a.steps)
    try:
        report = run_study(a.out, a.weights, a.patients, a.seed, a.data, cfg, progress=not a.no_progress)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
