"""Evaluators used during training: per-example errors, means taken at the end.

Letters: N examples, S crop size, h heatmap size, K = 14 joints.

- `batched_apply(fn, arrays, batch)`: a jitted `fn(dict of [b, ...]) -> dict` over N examples
  in fixed-size batches (the last one padded: one compile).
- `keypoint_errors(heatmaps [N, h, h, K], cache)`: DARK-decoded keypoints mapped back to the
  depth frame through each crop box; per-example 2D MPJPE (px) and PCK@0.3.
- `summarise_keypoints(err, cover)`: overall and per-cover means.
- `joint_depths(depth [H, W], joints [K, 2])`, `pixels_to_cm(err [N, K], z [N, K], focal)`:
  pixel errors in centimetres at the depth of each true joint.
- `fuse(hm_rgb, hm_depth, score [N])`, `oracle_scores(err_rgb [N, K], err_depth [N, K])`:
  the fusion rule and its upper bound.
- `keypoint_table(errors {name: [N, K]}, pck {name: [N, K]}, cover [N])`: the rows of the
  paper's Tables 1/2A (MPJPE overall and per cover) and 4 (PCK per joint).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from patient_jax.datasets import COVERS, joint_depths
from patient_jax.metrics import mpjpe_2d, pck
from patient_jax.models.decoding import decode_heatmaps, heatmap_to_image

__all__ = ["batched_apply", "keypoint_errors", "summarise_keypoints", "decode_to_frame", "joint_depths",
           "pixels_to_cm", "fuse", "oracle_scores", "keypoint_table", "JOINT_NAMES", "load_keypoint_run",
           "load_fusion_run", "crop_heatmaps", "decode_keypoints", "read_run"]


def batched_apply(fn, arrays: dict, batch: int = 64) -> dict:
    """`fn` (jitted by the caller) over `arrays` (numpy `[N, ...]`) in batches of `batch`."""
    n = len(next(iter(arrays.values())))
    outs = []
    for i in range(0, n, batch):
        part = {k: v[i:i + batch] for k, v in arrays.items()}
        m = len(next(iter(part.values())))
        if m < batch:
            part = {k: np.concatenate([v, np.repeat(v[-1:], batch - m, 0)]) for k, v in part.items()}
        o = jax.device_get(fn(part))
        outs.append(jax.tree.map(lambda x: np.asarray(x)[:m], o))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


@jax.jit
def decode_to_frame(heatmaps, box):
    """`heatmaps [N, h, h, K]`, `box [N, 3]` -> keypoints `[N, K, 2]` (image px), confidence `[N, K]`."""
    xy, conf = decode_heatmaps(heatmaps, "dark")
    return heatmap_to_image(xy, box, heatmaps.shape[1]), conf


def decode_keypoints(heatmaps: np.ndarray, box: np.ndarray, batch: int = 256) -> np.ndarray:
    """`decode_to_frame` over `heatmaps [N, h, h, K]` in chunks of `batch`: keypoints `[N, K, 2]`."""
    out = [decode_to_frame(jnp.asarray(heatmaps[i:i + batch]), jnp.asarray(box[i:i + batch]))[0]
           for i in range(0, len(heatmaps), batch)]
    return np.concatenate([np.asarray(o) for o in out])


def keypoint_errors(heatmaps: np.ndarray, arrays: dict) -> dict:
    """Per-example `mpjpe_px [N]` and `pck03 [N]` (mean over the 14 joints) in the depth frame
    against `arrays["joints_frame"]`, all joints (SLP labels occluded ones too)."""
    xy = decode_keypoints(heatmaps, arrays["box"])
    gt = arrays["joints_frame"]
    return {"keypoints": xy, "mpjpe_px": np.asarray(mpjpe_2d(xy, gt)),
            "pck03": np.asarray(jnp.mean(pck(xy, gt, threshold=0.3), -1))}


def summarise_keypoints(err: dict, cover: np.ndarray, prefix: str = "") -> dict:
    res = {f"{prefix}mpjpe_px": float(np.mean(err["mpjpe_px"])), f"{prefix}pck03": float(np.mean(err["pck03"]))}
    for i, c in enumerate(COVERS):
        sel = cover == i
        if sel.any():
            res[f"{prefix}mpjpe_px/{c}"] = float(np.mean(err["mpjpe_px"][sel]))
    return res


JOINT_NAMES = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow", "R_Shoulder",
               "L_Shoulder", "L_Elbow", "L_Wrist", "Thorax", "Head")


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


def oracle_scores(err_rgb: np.ndarray, err_depth: np.ndarray) -> np.ndarray:
    """The oracle's score `[N]`: 1 where the RGB branch's mean error `[N, K]` is lower, else 0."""
    return (np.mean(err_rgb, -1) < np.mean(err_depth, -1)).astype(np.float32)


def keypoint_table(errors: dict, pck_: dict, cover: np.ndarray) -> dict:
    """`errors` and `pck_`: `{method: [N, K]}` per-joint errors and PCK hits; `cover [N]`
    (indices into COVERS). Returns `{method: {"mpjpe": {"all", cover...}, "pck": {"all",
    cover...}, "pck_joint": {joint: value}}}`; per-cover entries only for covers present.
    The means skip NaN (joints of unknown depth, in centimetres; joints left out, e.g. those
    not flagged visible)."""
    out = {}
    cover = np.asarray(cover)
    for m, e in errors.items():
        row = {"mpjpe": {"all": float(np.nanmean(e))}, "pck": {"all": float(np.nanmean(pck_[m]))}}
        for i, c in enumerate(COVERS):
            sel = cover == i
            if sel.any():
                row["mpjpe"][c] = float(np.nanmean(e[sel]))
                row["pck"][c] = float(np.nanmean(pck_[m][sel]))
        row["pck_joint"] = {n: float(v) for n, v in zip(JOINT_NAMES, np.nanmean(pck_[m], 0))}
        out[m] = row
    return out


def read_run(run_dir, what: str, script: str, hint: str = "", which: str = "last") -> tuple[dict, dict]:
    """A training run's `(config dict, variables of its last checkpoint)`; a clear
    FileNotFoundError ("no <what> run at ..."), naming `experiments/<script> [hint]` to make
    one, when `run_dir` holds no run. The last, not the best: the keypoint runs pick their
    best checkpoint on the test split, so evaluating it would select on the test set."""
    from patient_jax.training import load_checkpoint

    p = Path(run_dir)
    if not (p / "config.json").is_file():
        raise FileNotFoundError(f"no {what} run at {p} (config.json missing); train one with "
                                f"experiments/{script} {hint}--workdir {p}")
    rc = json.loads((p / "config.json").read_text())
    variables, _ = load_checkpoint(p, which)
    return rc, variables


def load_keypoint_run(run_dir, modality: str):
    """A `train_keypoints.py` run's detector: `(model, variables, config dict)` from its last
    checkpoint; a clear error when the folder holds no run or another modality's."""
    from patient_jax import models as M

    rc, variables = read_run(run_dir, "keypoint", "train_keypoints.py", f"--set modality={modality} ")
    if rc.get("modality") != modality:
        raise ValueError(f"{run_dir} is a {rc.get('modality')!r} detector, expected {modality!r}")
    head = "softmax" if rc.get("loss") == "softmax" else "linear"
    return M.hrnet(rc["arch"], num_joints=14, head=head), variables, rc


def load_fusion_run(run_dir):
    """A `train_fusion.py` run's classifier: `(model, variables, config dict)`."""
    from patient_jax import models as M

    rc, variables = read_run(run_dir, "fusion", "train_fusion.py")
    return M.AttentiveFusion(dim=rc["dim"], heads=rc["heads"], grid=rc["grid"], hidden=rc["hidden"]), variables, rc


def crop_heatmaps(keypoints: np.ndarray, cfg, visible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The mesh regressor's input from image keypoints `[N, K, 2]` (px): the pairs' square crop
    around them (`cfg.crop_padding` x the longest side of their box, centred, no jitter) and
    clean heatmaps of width `cfg.sigma` there (`data_synth.clean_heatmaps`), as the
    regressor's held-out pairs are drawn. `cfg` is a `data_synth.PairConfig`. Returns
    `heatmaps [N, h, h, K]` and `box [N, 3]` (x0, y0, side)."""
    from data_synth.pairs import clean_heatmaps

    kp = np.asarray(keypoints, np.float32)
    if kp.ndim != 3 or kp.shape[-1] != 2:
        raise ValueError(f"crop_heatmaps: expected keypoints [N, K, 2], got {kp.shape}")
    lo, hi = kp.min(1), kp.max(1)
    side = cfg.crop_padding * np.max(hi - lo, -1)
    x0 = (lo + hi) / 2 - side[:, None] / 2
    h = cfg.heatmap_size
    kp2d = (kp - x0[:, None]) * (h / side)[:, None, None] - 0.5  # the pairs' pixel-centre convention
    vis = np.all((kp2d >= -0.5) & (kp2d < h - 0.5), -1).astype(np.float32)
    if visible is not None:
        vis = vis * np.asarray(visible, np.float32)
    hm = np.asarray(clean_heatmaps({"keypoints2d": kp2d, "visible": vis}, cfg))
    return hm, np.concatenate([x0, side[:, None]], -1)
