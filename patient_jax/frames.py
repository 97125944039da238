"""Input frames for `predict` from files, and what `patient-jax predict` writes.

Letters: H x W the depth frame, K = 14 keypoints, V vertices.

- `read_rgbd(rgb, depth, intrinsics=None)`: an RGB image (any format OpenCV reads,
  registered to the depth frame, the same H x W) and a depth map (`.npy` in metres or
  millimetres, or a 16-bit `.png` in millimetres, SLP's) -> `rgbd [H, W, 4]` float32 and
  `K [3, 3]` (a `.npy`, or a text file of 9 numbers; default SLP's depth camera).
- `slp_rgbd(root, subject, frame, cover, lab)`: one frame of an SLP-layout folder (real
  SLP or `patient-jax synth-slp`) -> `(rgbd, K, example)`.
- `write_prediction(out, pred, rgbd, K, body, weights)`: `prediction.json`, `mesh.ply`
  (camera coordinates, metres) and `overlay.png`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from patient_jax.inference import SLP_DEPTH_K

__all__ = ["read_rgbd", "read_depth", "read_intrinsics", "slp_rgbd", "write_prediction", "prediction_dict",
           "overlay"]


def read_depth(path) -> np.ndarray:
    """`[H, W]` float32 metres (0 = missing) from a `.npy` (float arrays whose largest value is
    below 20 are metres, anything else millimetres) or a 16-bit `.png` (millimetres)."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"depth file not found: {p}")
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"cannot read depth {p}: {e}") from None
        is_float = np.issubdtype(d.dtype, np.floating)
        if d.ndim == 3 and d.shape[-1] == 1:
            d = d[..., 0]
        if d.ndim != 2:
            raise ValueError(f"depth {p}: expected [H, W], got shape {d.shape}")
        d = d.astype(np.float32)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"depth {p} has non-finite values; mark missing depth with 0")
        return d if (is_float and d.max() < 20) else d / 1000.0
    if p.suffix.lower() == ".png":
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2 or d.dtype != np.uint16:
            raise ValueError(f"depth {p}: expected a single-channel 16-bit PNG in millimetres")
        return d.astype(np.float32) / 1000.0
    raise ValueError(f"depth {p}: expected a .npy or a 16-bit .png, got {p.suffix!r}")


def read_intrinsics(path) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {p}")
    try:
        K = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read intrinsics {p}: {e}") from None
    K = np.asarray(K, np.float32)
    if K.size != 9:
        raise ValueError(f"intrinsics {p}: expected a 3 x 3 matrix, got shape {K.shape}")
    return K.reshape(3, 3)


def read_rgbd(rgb, depth, intrinsics=None) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    d = read_depth(depth)
    p = Path(rgb)
    if not p.is_file():
        raise FileNotFoundError(f"RGB image not found: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read the RGB image {p}")
    if img.shape[:2] != d.shape:
        raise ValueError(f"the RGB image {p} is {img.shape[1]} x {img.shape[0]} px but the depth is "
                         f"{d.shape[1]} x {d.shape[0]}: predict needs RGB registered to the depth frame "
                         f"(SLPDataset warps SLP's RGB with its homography)")
    rgb01 = img[..., ::-1].astype(np.float32) / 255.0
    K = SLP_DEPTH_K.copy() if intrinsics is None else read_intrinsics(intrinsics)
    return np.concatenate([rgb01, d[..., None]], -1), K


def slp_rgbd(root, subject: int, frame: int, cover: str = "uncover", lab: str = "danaLab"):
    """`(rgbd [H, W, 4], K [3, 3], example)` of one SLP-layout frame (1-based frame number)."""
    from patient_jax.datasets import SLPDataset

    ds = SLPDataset(root, split="all", covers=(cover,), lab=lab, subjects=[int(subject)])
    hits = [i for i, (_, _, f) in enumerate(ds.index) if int(f) == int(frame)]
    if not hits:
        raise FileNotFoundError(f"SLP: no frame {frame} of {lab} subject {subject} ({cover}) under {root}; "
                                f"it has frames {sorted({int(f) for _, _, f in ds.index})}")
    ex = ds[hits[0]]
    rgbd = np.concatenate([ex["rgb"].astype(np.float32) / 255.0, ex["depth"][..., None]], -1)
    ext = ex.get("extras") or {}
    K = np.asarray(ext["depth_K"], np.float32) if "depth_K" in ext else SLP_DEPTH_K.copy()
    return rgbd, K, ex


def prediction_dict(pred, K, weights: str = "") -> dict:
    """One frame's `Prediction` as plain JSON-able lists."""
    from patient_jax.evaluation import JOINT_NAMES

    f = lambda a, n=2: np.round(np.asarray(a, np.float64), n).tolist()  # noqa: E731
    return {"weights": weights,
            "note": "trained on synthetic data only; not validated on patients; not a medical device",
            "keypoint_names": list(JOINT_NAMES), "keypoints_px": f(pred.keypoints),
            "confidence": f(pred.confidence, 3), "keypoints_rgb_px": f(pred.keypoints_rgb),
            "keypoints_depth_px": f(pred.keypoints_depth), "score_rgb_more_reliable": float(pred.score),
            "box_x0_y0_side_px": f(pred.box), "presence": float(pred.presence), "pose_axis_angle": f(pred.pose, 5),
            "betas": f(pred.betas, 4), "transl_m": f(pred.transl, 4), "keypoints3d_m": f(pred.keypoints3d, 4),
            "pelvis_m": f(pred.joints3d[0], 4), "intrinsics": f(K, 3)}


def overlay(rgbd: np.ndarray, pred, faces: np.ndarray, K: np.ndarray) -> np.ndarray:
    """`[H, 2W, 3]` BGR: RGB with each branch's keypoints (RGB blue, depth orange) and the fused
    ones (red); depth with the projected mesh (alpha-blended) and the fused keypoints; the
    fusion score written on it."""
    import cv2

    from patient_jax.viz import depth_image, draw_keypoints, label, render_mesh_camera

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
    import cv2

    import smpl

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d = prediction_dict(pred, K, weights)
    (out / "prediction.json").write_text(json.dumps(d, indent=1))
    smpl.save_mesh(out / "mesh.ply", np.asarray(pred.vertices), body)
    cv2.imwrite(str(out / "overlay.png"), overlay(rgbd, pred, np.asarray(body.faces), K))
    return {"json": str(out / "prediction.json"), "mesh": str(out / "mesh.ply"), "overlay": str(out / "overlay.png")}
