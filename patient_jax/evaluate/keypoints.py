"""The 2D keypoint evaluation: the fusion rule and its bounds, errors in centimetres, and the
rows of the paper's keypoint tables.

Letters: N examples, h heatmap size, K = 14 joints.

- `fuse(hm_rgb, hm_depth, score [N])`, `oracle_scores(err_rgb [N, K], err_depth [N, K])`:
  the fusion rule and its upper bound; `joint_oracle(...)`: the bound of a rule that picks
  a branch per joint (beyond the paper's one score a crop).
- `pixels_to_cm(err [N, K], z [N, K], focal)`: pixel errors in centimetres at the depth of
  each true joint.
- `keypoint_table(errors {name: [N, K]}, pck {name: [N, K]}, cover [N])`: the rows of the
  paper's Tables 1/2A (MPJPE overall and per cover) and 4 (PCK per joint).
"""

from __future__ import annotations

import numpy as np

from data_synth.slp_layout import KEYPOINT_NAMES
from patient_jax.metrics import per_cover

__all__ = ["pixels_to_cm", "fuse", "oracle_scores", "joint_oracle", "keypoint_table"]


def pixels_to_cm(err_px: np.ndarray, z: np.ndarray, focal) -> np.ndarray:
    """Pixel errors `[N, K]` as centimetres in the plane of each true joint: `err * z / f`
    (z `[N, K]` in metres, f in px: a number or `[N, 1]`); NaN where the depth is unknown
    (z = 0)."""
    z, err_px = np.asarray(z, np.float64), np.asarray(err_px, np.float64)
    if z.shape != err_px.shape:
        raise ValueError(f"pixels_to_cm: errors {err_px.shape} and depths {z.shape} must have one shape [N, K]")
    if not np.all(np.asarray(focal) > 0):
        raise ValueError(f"pixels_to_cm: the focal length must be > 0 px, got {focal}")
    return np.where(z > 0, np.asarray(err_px, np.float64) * z / np.asarray(focal, np.float64) * 100.0, np.nan)


def fuse(hm_rgb: np.ndarray, hm_depth: np.ndarray, score: np.ndarray) -> np.ndarray:
    """The fused heatmaps `s H_rgb + (1 - s) H_depth`: `[N, h, h, K]` twice, `score [N]`."""
    hm_rgb, hm_depth, s = np.asarray(hm_rgb), np.asarray(hm_depth), np.asarray(score, np.float32)
    if hm_rgb.shape != hm_depth.shape or hm_rgb.ndim != 4 or s.shape != hm_rgb.shape[:1]:
        raise ValueError(f"fuse: expected heatmaps [N, h, h, K] twice and score [N], got {hm_rgb.shape}, "
                         f"{hm_depth.shape}, {s.shape}")
    if not np.all((s >= 0) & (s <= 1)):
        raise ValueError("fuse: scores must be in [0, 1] (NaN included in what is refused)")
    s = s.reshape(-1, 1, 1, 1)
    return s * hm_rgb + (1.0 - s) * hm_depth


def _check_finite(who: str, err_rgb: np.ndarray, err_depth: np.ndarray) -> None:
    bad = int(np.sum(~np.isfinite(err_rgb)) + np.sum(~np.isfinite(err_depth)))
    if bad:
        raise ValueError(f"{who}: the branches' errors must be finite to choose between them; got {bad} "
                         f"NaN or infinite entries (RGB {err_rgb.shape}, depth {err_depth.shape})")


def oracle_scores(err_rgb: np.ndarray, err_depth: np.ndarray) -> np.ndarray:
    """The oracle's score `[N]`: 1 where the RGB branch's mean error `[N, K]` is lower, else 0.
    The errors must be finite: a NaN would compare as "not lower" and pick depth silently."""
    err_rgb, err_depth = np.asarray(err_rgb), np.asarray(err_depth)
    if err_rgb.ndim != 2 or err_rgb.shape != err_depth.shape:
        raise ValueError(f"oracle_scores: expected errors [N, K] twice, got {err_rgb.shape}, {err_depth.shape}")
    _check_finite("oracle_scores", err_rgb, err_depth)
    return (np.mean(err_rgb, -1) < np.mean(err_depth, -1)).astype(np.float32)


def joint_oracle(xy_rgb: np.ndarray, xy_depth: np.ndarray, err_rgb: np.ndarray,
                 err_depth: np.ndarray) -> np.ndarray:
    """Keypoints `[N, K, 2]` taking each joint from the branch whose error `[N, K]` is lower
    there (depth at a tie): the fused keypoints of a per-joint score of 0 or 1, the bound of
    any score per joint, as `oracle_scores` is for one score a crop. The errors must be finite
    (hide the joints left out after choosing, not before)."""
    xy_rgb, xy_depth = np.asarray(xy_rgb), np.asarray(xy_depth)
    err_rgb, err_depth = np.asarray(err_rgb), np.asarray(err_depth)
    if xy_rgb.shape != xy_depth.shape or xy_rgb.ndim != 3 or xy_rgb.shape[-1] != 2 \
            or err_rgb.shape != err_depth.shape or err_rgb.shape != xy_rgb.shape[:2]:
        raise ValueError(f"joint_oracle: expected keypoints [N, K, 2] twice and errors [N, K] twice, got "
                         f"{xy_rgb.shape}, {xy_depth.shape}, {err_rgb.shape}, {err_depth.shape}")
    _check_finite("joint_oracle", err_rgb, err_depth)
    return np.where((err_rgb < err_depth)[..., None], xy_rgb, xy_depth)


def keypoint_table(errors: dict, pck_: dict, cover: np.ndarray) -> dict:
    """`errors` and `pck_`: `{method: [N, K]}` per-joint errors and PCK hits; `cover [N]`
    (indices into COVERS). Returns `{method: {"mpjpe": {"all", cover...}, "pck": {"all",
    cover...}, "pck_joint": {joint: value}}}`; per-cover entries only for covers present.
    The means skip NaN (joints of unknown depth, in centimetres; joints left out, e.g. those
    not flagged visible)."""
    out = {}
    for m, e in errors.items():
        groups = per_cover({"mpjpe": e, "pck": pck_[m]}, cover, reduce=np.nanmean)
        row = {"mpjpe": {c: g["mpjpe"] for c, g in groups.items()}, "pck": {c: g["pck"] for c, g in groups.items()}}
        row["pck_joint"] = {n: float(v) for n, v in zip(KEYPOINT_NAMES, np.nanmean(pck_[m], 0))}
        out[m] = row
    return out
