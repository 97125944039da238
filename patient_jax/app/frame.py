"""One frame: `patient-jax predict` and `patient-jax isocenter`, and what they write.

Letters: H x W the depth frame, K = 14 keypoints, V vertices.

- `read_frame(rgb=, depth=, intrinsics=, slp=, subject=, frame=, cover=, lab=)`: the two
  ways to give a frame (files, or an SLP-layout folder) -> `(rgbd [H, W, 4], K [3, 3])`.
- `predict_frame(frame, weights, out)`: `predict` on it; `prediction.json`, `mesh.ply`
  (camera coordinates, metres) and `overlay.png`. With the compilation cache on (the CLI's
  default), `predict` is exported into the cache once (`serve.export.cached_predict`) and
  loaded from there: a second run neither traces nor compiles it.
- `isocenter_frame(frame, weights, protocol, out, ...)`: calibrate (or load the
  calibration), `predict`, `refine`, `isocenter`; `isocenter.json`, `side_view.png`, `mesh.ply`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import time

import cv2
import jax
import numpy as np

import smpl
from data_synth.slp_layout import KEYPOINT_NAMES
from patient_jax.clinical.isocentering import DEFAULT_ISOCENTER_HEIGHT, POOR_FIT, run_isocenter
from patient_jax.data.frames import read_depth, read_intrinsics, read_rgbd, slp_rgbd
from patient_jax.geometry.table import load_calibration, save_calibration, table_plane
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.types import Prediction, check_input
from patient_jax.serve.export import cached_predict
from patient_jax.infer.fitting import RefineConfig
from patient_jax.infer.pipeline import predict
from patient_jax.viz import depth_image, draw_keypoints, label, render_mesh_camera

__all__ = ["read_frame", "predict_frame", "isocenter_frame", "prediction_dict", "overlay", "write_prediction"]


def read_frame(rgb=None, depth=None, intrinsics=None, slp=None, subject=None, frame=None, cover: str = "uncover",
               lab: str = "danaLab") -> tuple[np.ndarray, np.ndarray]:
    """`(rgbd [H, W, 4], K [3, 3])` from `rgb` and `depth` files (and `intrinsics`), or from
    frame `frame` of `subject` under the SLP-layout root `slp` (`intrinsics` overrides its K)."""
    if bool(slp) == bool(rgb or depth):
        raise ValueError("give either --rgb IMG --depth DEPTH, or --slp ROOT --subject N --frame F --cover C")
    if slp:
        if subject is None or frame is None:
            raise ValueError("--slp needs --subject and --frame (and --cover, default uncover)")
        rgbd, K, _ = slp_rgbd(slp, subject, frame, cover, lab)
        return rgbd, (read_intrinsics(intrinsics) if intrinsics else K)
    if not (rgb and depth):
        raise ValueError("--rgb and --depth go together")
    return read_rgbd(rgb, depth, intrinsics)


def predict_frame(frame: dict, weights: str, out) -> dict:
    """`patient-jax predict`: `predict` with `weights` on `read_frame(**frame)`; writes
    `write_prediction`'s files to `out` and prints where."""
    rgbd, K = read_frame(**frame)
    t0 = time.perf_counter()
    run = cached_predict(weights, rgbd.shape[:2])  # with the compilation cache on (the CLI's default)
    if run is not None:
        check_input(rgbd, K, "predict")  # predict's checks, as without the cache
        o = run(rgbd[None], K[None])
        pred = Prediction(**{k: np.asarray(v)[0] for k, v in o.items()})
        body = smpl.load(run.meta["body_model"])
    else:
        params = load_pretrained(weights)
        pred = jax.block_until_ready(predict(params, rgbd, K))
        body = params.body
    files = write_prediction(out, pred, rgbd, K, body, str(weights))
    print(f"predict ({time.perf_counter() - t0:.1f} s with the compile): score P(RGB more reliable) = "
          f"{float(pred.score):.2f}; wrote {files['json']}, {files['mesh']}, {files['overlay']}")
    return files


def isocenter_frame(frame: dict, weights: str, protocol: str, out, empty_depth=None, calibration=None,
                    save_to=None, isocenter_height: float = DEFAULT_ISOCENTER_HEIGHT, refine: bool = True,
                    refine_steps: int | None = None) -> dict:
    """`patient-jax isocenter`: the table from an empty-table depth frame (`empty_depth`, saved
    to `save_to` when given) or a saved `calibration`, then `run_isocenter` on
    `read_frame(**frame)`; prints the result."""
    if bool(empty_depth) == bool(calibration):
        raise ValueError("give the table's calibration: --empty-depth DEPTH (an empty-table frame) or "
                         "--calibration FILE.json (a saved one)")
    rgbd, K = read_frame(**frame)
    if empty_depth:
        table = table_plane(read_depth(empty_depth), K)
        if save_to:
            save_calibration(table, save_to)
    else:
        table = load_calibration(calibration)
    params = load_pretrained(weights)
    cfg = False if not refine else RefineConfig(**({} if refine_steps is None else {"steps": refine_steps}))
    d = run_isocenter(rgbd, K, params, table, protocol, out, isocenter_height, cfg, str(weights))
    print(f"isocenter {protocol}: thickness {d['thickness_m'] * 1000:.0f} mm, centre {d['centre_height_m'] * 1000:.0f} "
          f"mm above the table; move the table {d['table_move_m'] * 1000:+.0f} mm; wrote {out}/isocenter.json, "
          f"side_view.png, mesh.ply")
    if "fit_quality" in d:
        print(f"refine fit quality {d['fit_quality']:.2f} (depth {d['fit_quality_parts']['depth']:.2f}, keypoints "
              f"{d['fit_quality_parts']['keypoints']:.2f}; 1 = every body sample and keypoint agrees)")
        if d["poor_fit"]:
            print(f"warning: a poor fit (quality below {POOR_FIT}): check side_view.png before moving the table",
                  file=sys.stderr)
    return d


def prediction_dict(pred, K, weights: str = "") -> dict:
    """One frame's `Prediction` as plain JSON-able lists."""
    f = lambda a, n=2: np.round(np.asarray(a, np.float64), n).tolist()  # noqa: E731
    return {"weights": weights,
            "note": "trained on synthetic data only; not validated on patients; not a medical device",
            "keypoint_names": list(KEYPOINT_NAMES), "keypoints_px": f(pred.keypoints),
            "confidence": f(pred.confidence, 3), "keypoints_rgb_px": f(pred.keypoints_rgb),
            "keypoints_depth_px": f(pred.keypoints_depth), "score_rgb_more_reliable": float(pred.score),
            "box_x0_y0_side_px": f(pred.box), "presence": float(pred.presence), "pose_axis_angle": f(pred.pose, 5),
            "betas": f(pred.betas, 4), "transl_m": f(pred.transl, 4), "keypoints3d_m": f(pred.keypoints3d, 4),
            "pelvis_m": f(pred.joints3d[0], 4), "intrinsics": f(K, 3)}


def overlay(rgbd: np.ndarray, pred, faces: np.ndarray, K: np.ndarray) -> np.ndarray:
    """`[H, 2W, 3]` BGR: RGB with each branch's keypoints (RGB blue, depth orange) and the fused
    ones (red); depth with the projected mesh (alpha-blended) and the fused keypoints; the
    fusion score written on it."""
    H, W = rgbd.shape[:2]
    rgb = np.clip(np.round(rgbd[..., 2::-1] * 255), 0, 255).astype(np.uint8)  # RGB -> BGR
    left = draw_keypoints(rgb, np.asarray(pred.keypoints_rgb), (255, 128, 0), 2)
    left = draw_keypoints(left, np.asarray(pred.keypoints_depth), (0, 160, 255), 2)
    left = draw_keypoints(left, np.asarray(pred.keypoints), (0, 0, 255), 3)
    dimg = depth_image(rgbd[..., 3])
    S = max(H, W)
    mesh = render_mesh_camera(np.asarray(pred.vertices), faces, K, S)[:H, :W]
    m = np.any(mesh < 250, -1)
    right = dimg.copy()
    right[m] = (0.45 * dimg[m] + 0.55 * mesh[m] * np.array([0.6, 0.8, 1.0])).astype(np.uint8)
    right = draw_keypoints(right, np.asarray(pred.keypoints), (0, 0, 255), 3)
    x0, y0, s = (int(round(v)) for v in np.asarray(pred.box))
    cv2.rectangle(right, (x0, y0), (x0 + s, y0 + s), (0, 200, 0), 1)
    left = label(left, f"score P(RGB) = {float(pred.score):.2f}", (255, 255, 255))
    right = label(right, "mesh + fused keypoints", (255, 255, 255))
    cv2.putText(left, "RGB blue, depth orange, fused red", (8, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([left, right], 1)


def write_prediction(out, pred, rgbd: np.ndarray, K: np.ndarray, body, weights: str = "") -> dict:
    """`out/prediction.json`, `out/mesh.ply`, `out/overlay.png` of one frame's prediction."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d = prediction_dict(pred, K, weights)
    (out / "prediction.json").write_text(json.dumps(d, indent=1))
    smpl.save_mesh(out / "mesh.ply", np.asarray(pred.vertices), body)
    cv2.imwrite(str(out / "overlay.png"), overlay(rgbd, pred, np.asarray(body.faces), K))
    return {"json": str(out / "prediction.json"), "mesh": str(out / "mesh.ply"), "overlay": str(out / "overlay.png")}
