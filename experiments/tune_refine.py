"""`refine`'s weights chosen on the validation split (`patient_jax.clinical.refine_tuning`).

    python experiments/tune_refine.py --out out/tune_refine \
        --sweep w_keypoints=0.05,0.2,0.8 --sweep w_free_space=0.005,0.02,0.08 --sweep w_pose=0.01,0.05,0.2

Renders `--frames` poses of the danaLab validation subjects (81-90) with empty-table frames
(`--data ROOT` reads them instead), runs `predict` once and `refine` with each value of each
field (one field at a time), and writes `REPORT.md`, `sweep.json` and `sweep.csv`. Only
validation subjects are accepted.
"""

import argparse
import sys

from data_synth.slp_layout import parse_subjects
from patient_jax.clinical.refine_tuning import run_refine_sweep


def _value(v: str):
    """A number, else the text (`surfaces=head,height`)."""
    try:
        return float(v)
    except ValueError:
        return v.strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--sweep", action="append", required=True, metavar="FIELD=V1,V2,...",
                    help="a RefineConfig field and its values")
    ap.add_argument("--base", action="append", default=[], metavar="FIELD=V",
                    help="start every run from this RefineConfig value (a combination's check)")
    ap.add_argument("--weights", default="synthetic-small")
    ap.add_argument("--data", default=None, help="an SLP-layout root with the validation subjects and empty frames")
    ap.add_argument("--subjects", default="81-90")
    ap.add_argument("--frames", type=int, default=1)
    ap.add_argument("--seed", type=int, default=4343)
    ap.add_argument("--tie", type=float, default=1.0, help="mm: the current value is kept unless beaten by more")
    ap.add_argument("--criterion", default="iso_mm", choices=("iso_mm", "abs_mpjpe"))
    ap.add_argument("--allow-worse", action="store_true",
                    help="let a value be chosen that leaves refine worse than predict on a mesh metric under a cover")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        fields = {}
        for item in a.sweep:
            name, _, vals = item.partition("=")
            if not vals:
                raise ValueError(f"--sweep expects FIELD=V1,V2,..., got {item!r}")
            fields[name.strip()] = [_value(v) for v in vals.split(",")]
        base = {}
        for item in a.base:
            name, _, val = item.partition("=")
            if not val:
                raise ValueError(f"--base expects FIELD=V, got {item!r}")
            base[name.strip()] = _value(val)
        report = run_refine_sweep(a.out, fields, a.weights, a.data, parse_subjects(a.subjects), a.frames, a.seed,
                                  progress=not a.no_progress, base=base, tie_mm=a.tie,
                                  criterion=a.criterion, no_worse=not a.allow_worse)
    except (ValueError, FileNotFoundError) as e:
        print(f"tune_refine: error: {e}", file=sys.stderr)
        return 2
    print(report.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
