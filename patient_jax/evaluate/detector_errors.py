"""The detectors' fused keypoint errors and confidences on the validation split, measured once
after they are trained: what the mesh regressor's input noise is drawn from
(`RegressorConfig.noise_from`, `data_synth.pairs` residuals).

    measure_detectors("out/v2/runs/shipped", "out/v2/slp_shipped", "out/v2/detector_errors")

Letters: N frames, K = 14 joints.

Full-frame `predict` (the patient finder, both detectors, the fusion score; the regressor is
not used) on every validation frame (danaLab 81-90, every cover). Each fused keypoint's error
is divided by its frame's regressor-crop side (`regressor_padding` x the true keypoints'
longest side, at least 16 px), the unit the synthetic pairs' crops share, and kept with its
confidence (`Prediction.confidence`). `conf_ref`, the confidence that maps to a full-strength
Gaussian (`data_synth.confidence_amplitude`), is the 90th percentile of them.
Writes `detector_errors.npz` (error [N, K, 2], confidence [N, K], conf_ref, the fused
`keypoints` and true `joints` [N, K, 2] px, subject, frame, cover), `detector_errors.json` (per-joint and per-cover figures) and `REPORT.md`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

import smpl
from data_synth.slp_layout import COVERS, KEYPOINT_NAMES, parse_subjects
from patient_jax.data.frames import load_frames, stack_rows
from patient_jax.evaluate.report import md_table, print_report, write_markdown
from patient_jax.evaluate.tuning import validation_subjects
from patient_jax.infer.batching import predict_all
from patient_jax.infer.networks import init_params
from patient_jax.infer.runs import detector_runs
from patient_jax.infer.types import PredictParams
from patient_jax.metrics import keypoint_errors

__all__ = ["main", "normalised_errors", "measure_detectors", "CONF_QUANTILE"]

CONF_QUANTILE = 90  # conf_ref: this percentile of the measured confidences


def normalised_errors(pred_kp: np.ndarray, true_kp: np.ndarray, padding: float) -> np.ndarray:
    """`[N, K, 2]` errors (predicted - true, px) over each frame's crop side: `padding` x the
    true keypoints' longest side (at least 16 px), `geometry.camera.keypoint_box`'s."""
    side = np.maximum(padding * (true_kp.max(1) - true_kp.min(1)).max(-1), 16.0)
    return ((pred_kp - true_kp) / side[:, None, None]).astype(np.float32)


def measure_detectors(runs, data, out, subjects=range(81, 91), batch: int = 8, progress: bool = True) -> Path:
    """`runs/{rgb,depth,fusion}` on the validation `subjects` of `data/danaLab` (see the module
    docstring); returns the path of `detector_errors.npz`."""
    subjects = validation_subjects(subjects, "measure_detectors")
    runs, out = Path(runs), Path(out)
    cfg, (v_r, v_d, v_f) = detector_runs(runs / "rgb", runs / "depth", runs / "fusion")
    body = smpl.load(cfg.body_model)
    reg = init_params(jax.random.PRNGKey(0), cfg, body).regressor  # not used by the keypoints
    params = PredictParams(rgb=v_r, depth=v_d, fusion=v_f, regressor=reg, body=body, config=cfg)
    rows = load_frames(data, "danaLab", subjects)
    if not rows:
        raise FileNotFoundError(f"measure_detectors: no frames of subjects {subjects} under {Path(data) / 'danaLab'}")
    pred = jax.tree.map(np.asarray, predict_all(params, rows, batch, progress))
    gt = stack_rows(rows, "joints").astype(np.float32)
    err = normalised_errors(pred.keypoints, gt, cfg.regressor_padding)
    conf = pred.confidence.astype(np.float32)
    conf_ref = float(np.percentile(conf, CONF_QUANTILE))
    cover = np.array([r["cover"] for r in rows], np.int32)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "detector_errors.npz"
    np.savez(path, error=err, confidence=conf, conf_ref=np.float32(conf_ref), keypoints=pred.keypoints.astype(np.float32),
             joints=gt,
             subject=np.array([r["subject"] for r in rows], np.int32), frame=np.array([r["frame"] for r in rows],
                                                                                     np.int32), cover=cover)
    norm = np.linalg.norm(err, axis=-1)
    px = keypoint_errors(pred.keypoints, gt)
    summary = {"frames": len(rows), "subjects": subjects, "data": str(Path(data).resolve()),
               "runs": str(runs.resolve()), "conf_ref": conf_ref, "conf_quantile": CONF_QUANTILE,
               "fused_mpjpe_px": float(np.mean(px["mpjpe_px"])), "fused_pck03_%": float(100 * np.mean(px["pck03"])),
               "per_joint": {n: {"median_error": float(np.median(norm[:, k])),
                                 "p90_error": float(np.percentile(norm[:, k], 90)),
                                 "median_confidence": float(np.median(conf[:, k]))}
                             for k, n in enumerate(KEYPOINT_NAMES)},
               "per_cover": {c: {"median_error": float(np.median(norm[cover == i])),
                                 "median_confidence": float(np.median(conf[cover == i]))}
                             for i, c in enumerate(COVERS) if np.any(cover == i)},
               "confidence_vs_error": _binned(conf.reshape(-1), norm.reshape(-1))}
    (out / "detector_errors.json").write_text(json.dumps(summary, indent=2))
    table = [[n, f"{v['median_error']:.3f}", f"{v['p90_error']:.3f}", f"{v['median_confidence']:.3f}"]
             for n, v in summary["per_joint"].items()]
    write_markdown(out / "REPORT.md", [
        "# The detectors' fused errors on the validation split (synthetic frames)", "",
        f"{len(rows)} frames of danaLab subjects {subjects[0]}-{subjects[-1]} under {data}, full-frame predict: "
        f"fused 2D MPJPE {summary['fused_mpjpe_px']:.1f} px, PCK@0.3 (all 14 joints) "
        f"{summary['fused_pck03_%']:.1f}%. Errors in units of the regressor crop's side; conf_ref "
        f"(the {CONF_QUANTILE}th percentile of the confidences) {conf_ref:.4f}.", "",
        *md_table(["joint", "median error", "p90 error", "median confidence"], table)])
    return path


def _binned(conf: np.ndarray, err: np.ndarray, bins: int = 5) -> list[dict]:
    """The median error in confidence quantile bins: whether a lower confidence means a larger error."""
    edges = np.percentile(conf, np.linspace(0, 100, bins + 1))
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (conf >= lo) & (conf <= hi)
        rows.append({"confidence": [float(lo), float(hi)], "median_error": float(np.median(err[m])), "n": int(m.sum())})
    return rows


def main(argv=None) -> int:
    """`python experiments/measure_detectors.py` (and `python -m patient_jax.evaluate.detector_errors`)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True)
    ap.add_argument("--data", required=True, help="an SLP-layout root holding the validation subjects")
    ap.add_argument("--out", required=True)
    ap.add_argument("--subjects", default="81-90")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    return print_report("measure_detectors", lambda: measure_detectors(
        a.runs, a.data, a.out, parse_subjects(a.subjects), progress=not a.no_progress))


if __name__ == "__main__":
    sys.exit(main())
