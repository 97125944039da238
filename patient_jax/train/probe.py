"""A k-NN probe of a backbone's features: how much of the pose they hold, without training.

Letters: N bank examples (labelled training crops), M queries (validation crops), F feature
width, K = 14 joints, S crop side, g the probe's grid.

The features are what a detector's head reads, the HRNet's highest-resolution branch
(`aux["features"]`), averaged onto a `g x g` grid, flattened and l2-normalised (`grid_features`).
Each validation crop takes the mean crop-px keypoints of its `k` nearest training crops by
cosine similarity (`knn_predict`), mapped back to depth-frame px through its box; the error
is the 2D MPJPE and PCK@0.3 of `metrics`, per cover. Two baselines give the scale: the
network's raw input on the same grid (`input_features`) and the same network at its random
initialisation. A pretrained backbone is worth something where it beats both.
`flip_similarity` measures how far the features ignore a left-right mirror (SimSiam's views
are flipped at random, which asks exactly that of them).

The SimSiam task (`train.tasks.simsiam`) runs the probe on the validation split every
`eval_every` steps and writes `probe.json` (the backbone against both baselines) at the end.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from patient_jax.metrics import keypoint_errors, per_cover

__all__ = ["knn_predict", "grid_features", "input_features", "crop_to_frame", "knn_keypoints", "probe_summary",
           "flip_similarity"]


def knn_predict(bank: ArrayLike, targets: ArrayLike, queries: ArrayLike, k: int, chunk: int = 1024) -> np.ndarray:
    """`bank [N, F]`, `targets [N, T]`, `queries [M, F]` -> `[M, T]`: for each query, the mean
    target of the `k` bank rows of highest cosine similarity (ties: the lower index). Rows of
    zero norm have similarity 0 to everything."""
    bank, targets, queries = (np.asarray(a, np.float64) for a in (bank, targets, queries))
    if bank.ndim != 2 or queries.ndim != 2 or bank.shape[1] != queries.shape[1]:
        raise ValueError(f"knn_predict: expected bank [N, F] and queries [M, F] of one F, got {bank.shape} and "
                         f"{queries.shape}")
    if targets.ndim != 2 or len(targets) != len(bank):
        raise ValueError(f"knn_predict: expected targets [N, T] with N = {len(bank)}, got {targets.shape}")
    if not 1 <= k <= len(bank):
        raise ValueError(f"knn_predict: k must be in [1, {len(bank)}] (the bank's rows), got {k}")
    if not (np.all(np.isfinite(bank)) and np.all(np.isfinite(queries))):
        raise ValueError("knn_predict: the features hold NaN or inf")

    def unit(a):
        n = np.linalg.norm(a, axis=1, keepdims=True)
        return np.where(n > 0, a / np.where(n > 0, n, 1.0), 0.0)
    b, out = unit(bank), []
    for lo in range(0, len(queries), chunk):
        sim = unit(queries[lo:lo + chunk]) @ b.T
        idx = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        out.append(targets[idx].mean(1))
    return np.concatenate(out) if out else np.zeros((0, targets.shape[1]))


def _grid(x: jax.Array, g: int) -> jax.Array:
    B, H, W, C = x.shape
    if H % g or W % g:
        raise ValueError(f"probe: a {H} x {W} map does not divide into a {g} x {g} grid")
    return x.reshape(B, g, H // g, g, W // g, C).mean((2, 4)).reshape(B, -1)


def grid_features(model, variables: dict, images: ArrayLike, g: int = 4, batch: int = 64) -> np.ndarray:
    """`images [N, S, S, C]` (network input) -> `[N, g * g * F]`: the HRNet's `aux["features"]`
    averaged onto a `g x g` grid (eval mode: the running batch statistics)."""
    fn = _grid_fn(model, g)
    images = np.asarray(images, np.float32)
    return np.concatenate([np.asarray(fn(variables, images[i:i + batch])) for i in range(0, len(images), batch)])


@functools.lru_cache(maxsize=8)
def _grid_fn(model, g: int):
    """One compile per (model, grid), the variables an argument (Linen modules hash by their fields)."""
    return jax.jit(lambda v, x: _grid(model.apply(v, x)[1]["features"], g))


def input_features(images: ArrayLike, g: int = 4) -> np.ndarray:
    """The raw network input on the same grid: `[N, S, S, C]` -> `[N, g * g * C]`."""
    return np.asarray(_grid(jnp.asarray(images, jnp.float32), g))


def flip_similarity(feats: ArrayLike, feats_flipped: ArrayLike) -> dict:
    """How far features ignore a left-right mirror: `feats [M, F]` of crops and `feats_flipped
    [M, F]` of the same crops mirrored, both centred on `feats`' mean, then l2-normalised.
    `{"flip": mean cos(f(x), f(mirror x)), "other": mean cos(f(x), f(y)) over pairs of
    different crops}`. A mirrored crop is another pose (left and right swap), so a backbone
    for keypoints should keep "flip" well below 1; near 1, it has learnt the mirror away."""
    a, b = np.asarray(feats, np.float64), np.asarray(feats_flipped, np.float64)
    if a.ndim != 2 or a.shape != b.shape or len(a) < 2:
        raise ValueError(f"flip_similarity: expected two [M, F] arrays of one shape, M >= 2, got {a.shape} and "
                         f"{b.shape}")
    mu = a.mean(0)

    def unit(x):
        n = np.linalg.norm(x, axis=1, keepdims=True)
        return np.where(n > 0, x / np.where(n > 0, n, 1.0), 0.0)
    a, b = unit(a - mu), unit(b - mu)
    m = len(a)
    return {"flip": float(np.mean(np.sum(a * b, 1))),
            "other": float((np.sum(a @ a.T) - np.sum(a * a)) / (m * (m - 1)))}


def crop_to_frame(xy: ArrayLike, box: ArrayLike, size: int) -> np.ndarray:
    """Crop px `[M, K, 2]` of a `size` crop of `box [M, 3]` = (x0, y0, side) -> frame px
    (`data.readers.crop_example`'s convention: `x = x0 + (p + 0.5) * side / size`)."""
    xy, box = np.asarray(xy, np.float64), np.asarray(box, np.float64)
    return box[:, None, :2] + (xy + 0.5) * box[:, None, 2:3] / size


def knn_keypoints(bank_feats: ArrayLike, bank_joints: ArrayLike, query_feats: ArrayLike, query_box: ArrayLike,
                  size: int, k: int) -> np.ndarray:
    """The probe's keypoints: `bank_joints [N, K, 2]` crop px of `size` crops -> `[M, K, 2]`
    frame px for the queries (their boxes `[M, 3]`)."""
    bj = np.asarray(bank_joints, np.float64)
    if bj.ndim != 3 or bj.shape[-1] != 2:
        raise ValueError(f"knn_keypoints: expected bank_joints [N, K, 2], got {bj.shape}")
    pred = knn_predict(bank_feats, bj.reshape(len(bj), -1), query_feats, k).reshape(-1, *bj.shape[1:])
    return crop_to_frame(pred, query_box, size)


def probe_summary(xy: np.ndarray, val: dict) -> dict:
    """2D MPJPE (px) and PCK@0.3 of probe keypoints `[M, K, 2]` against a validation cache's
    arrays (`joints_frame`, `cover`): `{"mpjpe_px": {"all": .., <cover>: ..}, "pck03": {...}}`."""
    groups = per_cover(keypoint_errors(xy, val["joints_frame"]), val["cover"])
    return {"mpjpe_px": {c: g["mpjpe_px"] for c, g in groups.items()},
            "pck03": {c: g["pck03"] for c, g in groups.items()}}
