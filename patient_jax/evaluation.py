"""Evaluators used during training: per-example errors, means taken at the end.

Letters: N examples, S crop size, h heatmap size, K = 14 joints.

- `batched_apply(fn, arrays, batch)`: a jitted `fn(dict of [b, ...]) -> dict` over N examples
  in fixed-size batches (the last one padded: one compile).
- `keypoint_errors(heatmaps [N, h, h, K], cache)`: DARK-decoded keypoints mapped back to the
  depth frame through each crop box; per-example 2D MPJPE (px) and PCK@0.3.
- `summarise_keypoints(err, cover)`: overall and per-cover means.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from patient_jax.datasets import COVERS
from patient_jax.metrics import mpjpe_2d, pck
from patient_jax.models.decoding import decode_heatmaps, heatmap_to_image

__all__ = ["batched_apply", "keypoint_errors", "summarise_keypoints", "decode_to_frame"]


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


def keypoint_errors(heatmaps: np.ndarray, arrays: dict) -> dict:
    """Per-example `mpjpe_px [N]` and `pck03 [N]` (mean over the 14 joints) in the depth frame
    against `arrays["joints_frame"]`, all joints (SLP labels occluded ones too)."""
    out = [decode_to_frame(jnp.asarray(heatmaps[i:i + 256]), jnp.asarray(arrays["box"][i:i + 256]))
           for i in range(0, len(heatmaps), 256)]
    xy = np.concatenate([np.asarray(o[0]) for o in out])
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
