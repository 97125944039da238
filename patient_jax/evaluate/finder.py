"""The patient finder's box errors on the validation split: what the training crops' jitter is
drawn from (`KeypointConfig.crop_jitter`).

    measure_finder("out/v2/slp_shipped", "out/v2/finder")      # -> finder_errors.json, .csv, REPORT.md

Letters: N frames, K = 14 joints.

For each validation frame (danaLab 81-90, every cover), `infer.find_patient`'s box (no network:
the mattress plane and the foreground above it) is compared with the training crops' nominal box
(`data.readers.crop_example`: `padding` x the true joints' longest side, centred):
- `shift` = (finder centre - nominal centre) / nominal side, per axis;
- `log_scale` = log(finder side / nominal side);
- `log_aspect` = log of the foreground's extent's width / height over the joints' box's. Both
  crops are square, so the aspect does not change a crop; it is reported, not drawn.
The jitter is a Gaussian with the errors' mean and standard deviation: the finder's failures (its
heavy tails: on the randomised validation frames the 5th-95th percentiles of the x shift are
-0.02..+0.14 of the side, while 1.4826 x MAD is 0.013) are exactly what the detectors must
survive, so they widen it. The robust fit (median, 1.4826 x MAD) and the percentiles are
reported beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_synth.slp_layout import COVERS, parse_subjects
from patient_jax.data.frames import load_frames
from patient_jax.evaluate.report import md_table, print_report, write_markdown
from patient_jax.evaluate.tuning import validation_subjects
from patient_jax.infer.pipeline import find_patient
from patient_jax.infer.types import PredictConfig

__all__ = ["main", "box_errors", "fit_jitter", "measure_finder"]


def _extent(mask: np.ndarray):
    ys, xs = np.nonzero(mask)
    if len(xs) < 16:
        return None
    (x0, x1), (y0, y1) = np.percentile(xs, [1, 99]), np.percentile(ys, [1, 99])
    return max(x1 - x0, 1.0), max(y1 - y0, 1.0)


def box_errors(box: np.ndarray, height: np.ndarray, joints: np.ndarray, cfg: PredictConfig,
               padding: float = 1.2) -> dict:
    """One frame: the finder's `box [3]` and `height [H, W]` (`find_patient`), the true
    `joints [K, 2]` -> `{shift_x, shift_y, log_scale, log_aspect}` (see the module docstring)."""
    lo, hi = joints.min(0), joints.max(0)
    side = max(padding * float(np.max(hi - lo)), 16.0)  # crop_example's nominal box
    c_true = (lo + hi) / 2
    c_find = box[:2] + box[2] / 2 - 0.5  # the crops' convention: centre = x0 + side / 2 - 0.5
    ext = _extent((height > cfg.fg_height) & (height < 1.0))
    kw, kh = max(hi[0] - lo[0], 1.0), max(hi[1] - lo[1], 1.0)
    aspect = float(np.log((ext[0] / ext[1]) / (kw / kh))) if ext else float("nan")
    return {"shift_x": float((c_find[0] - c_true[0]) / side), "shift_y": float((c_find[1] - c_true[1]) / side),
            "log_scale": float(np.log(box[2] / side)), "log_aspect": aspect}


def _robust(x: np.ndarray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    med = float(np.median(x))
    return med, float(1.4826 * np.median(np.abs(x - med)))


def fit_jitter(rows: list[dict]) -> dict:
    """Per-frame errors (`box_errors`) -> the jitter (`data.augment.AugConfig` fields) and stats."""
    stats = {}
    for k in ("shift_x", "shift_y", "log_scale", "log_aspect"):
        x = np.array([r[k] for r in rows], np.float64)
        x = x[np.isfinite(x)]
        med, rstd = _robust(x)
        stats[k] = {"median": med, "robust_std": rstd, "mean": float(x.mean()), "std": float(x.std()),
                    "p5": float(np.percentile(x, 5)), "p95": float(np.percentile(x, 95)), "n": int(len(x))}
    jitter = {"shift_mean": [stats["shift_x"]["mean"], stats["shift_y"]["mean"]],
              "shift_std": [stats["shift_x"]["std"], stats["shift_y"]["std"]],
              "log_scale_mean": stats["log_scale"]["mean"], "log_scale_std": stats["log_scale"]["std"]}
    return {"jitter": jitter, "stats": stats}


def measure_finder(data, out, lab: str = "danaLab", subjects=range(81, 91), cfg: PredictConfig = PredictConfig(),
                   progress: bool = True) -> Path:
    """The finder's box errors on `subjects` (validation only) of `data/lab`: writes
    `out/finder_errors.json` (`{"jitter", "stats", "per_cover", ...}`), `finder_errors.csv`
    (one row a frame) and `REPORT.md`; returns the JSON's path."""
    subjects = validation_subjects(subjects, "measure_finder")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frames = load_frames(data, lab, subjects)
    if not frames:
        raise FileNotFoundError(f"measure_finder: no frames of subjects {subjects} under {Path(data) / lab}")
    find = jax.jit(lambda d: find_patient(d, cfg))
    rows = []
    for f in tqdm(frames, desc="finder boxes", disable=not progress):
        box, _, height = (np.asarray(a) for a in find(f["rgbd"][..., 3]))
        rows.append({"subject": f["subject"], "frame": f["frame"], "cover": COVERS[f["cover"]],
                     **box_errors(box, height, np.asarray(f["joints"]), cfg)})
    fit = fit_jitter(rows)
    per_cover = {c: fit_jitter([r for r in rows if r["cover"] == c])["stats"] for c in COVERS
                 if any(r["cover"] == c for r in rows)}
    result = {**fit, "per_cover": per_cover, "frames": len(rows), "lab": lab, "subjects": subjects,
              "data": str(Path(data).resolve()), "predict_config": {k: getattr(cfg, k) for k in
                                                                   ("fg_height", "fg_box_scale", "plane_stride",
                                                                    "plane_below")}}
    path = out / "finder_errors.json"
    path.write_text(json.dumps(result, indent=2))
    with open(out / "finder_errors.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    table = [[k, f"{s['median']:+.4f}", f"{s['robust_std']:.4f}", f"{s['mean']:+.4f}", f"{s['std']:.4f}",
              f"{s['p5']:+.4f}", f"{s['p95']:+.4f}"] for k, s in fit["stats"].items()]
    write_markdown(out / "REPORT.md", ["# The patient finder's box errors (synthetic validation frames)", "",
        f"{len(rows)} frames of {lab} subjects {subjects[0]}-{subjects[-1]} under {data}; units of the nominal "
        "crop's side (shift) and natural logs (scale, aspect). The training crops' jitter is a Gaussian of "
        "the shift's and the scale's mean and std (their tails included); the aspect does not change a square "
        "crop.", "",
        *md_table(["error", "median", "robust std", "mean", "std", "p5", "p95"], table)])
    return path


def main(argv=None) -> int:
    """`python experiments/measure_finder.py` (and `python -m patient_jax.evaluate.finder`)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="an SLP-layout root holding the validation subjects")
    ap.add_argument("--out", required=True)
    ap.add_argument("--subjects", default="81-90")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    return print_report("measure_finder", lambda: measure_finder(
        a.data, a.out, subjects=parse_subjects(a.subjects), progress=not a.no_progress))


if __name__ == "__main__":
    sys.exit(main())
