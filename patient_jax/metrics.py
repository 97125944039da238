"""Pose and shape metrics: pure, jittable, batched over any leading dims `...`.

Letters: K keypoints (14, LSP order), J joints, S betas, V vertices. Each function returns
per-example (or per-joint) values; callers take the means (big_vision's per-example
evaluators). Units are those of the input.

- `mpjpe_2d(pred [..., K, 2], target, visible=None) -> [...]`
- `pck(pred, target, visible=None, threshold=0.3, ref=(8, 3)) -> [..., K]` (torso: R_Shoulder-L_Hip)
- `pckh(pred, target, threshold=0.5)`: normalised by the Head-Thorax length (13, 12)
- `mpjpe_3d(pred [..., J, 3], target, root=(2, 3)) -> [...]` after subtracting the mean of the
  `root` joints (the hips' midpoint for the 14 keypoints; 0 for SMPL's pelvis; None: none)
- `pa_mpjpe(pred, target) -> [...]`: after a similarity Procrustes alignment (rotation without
  reflection, isotropic scale, translation) of pred onto target
- `pve_t_sc(model, pred_betas [..., S], target_betas) -> [...]`: STRAPS' scale-corrected
  per-vertex error of the zero-pose meshes

And the means, after big_vision's evaluators (N examples):
- `keypoint_errors(keypoints [N, K, 2], target) -> {"mpjpe_px" [N], "pck03" [N], "pck03_limbs" [N]}`
- `per_cover(values {name: [N, ...]}, cover [N]) -> {"all" | cover: {name: mean, "frames"}}`:
  the one per-cover summary (`data_synth.slp_layout.COVERS`); `summarise_keypoints` flattens
  `keypoint_errors`' for the training logs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from data_synth.slp_layout import COVERS

__all__ = ["LIMB_JOINTS", "mpjpe_2d", "pck", "pckh", "mpjpe_3d", "pa_mpjpe", "procrustes_align", "pve_t_sc", "keypoint_errors",
           "per_cover", "summarise_keypoints"]


def _pair(pred, target, d, name):
    p, t = jnp.asarray(pred), jnp.asarray(target)
    if p.shape != t.shape or p.ndim < 2 or p.shape[-1] != d:
        raise ValueError(f"{name}: expected pred and target [..., N, {d}] of one shape, got "
                         f"{tuple(p.shape)} and {tuple(t.shape)}")
    dt = jnp.promote_types(jnp.promote_types(p.dtype, t.dtype), jnp.float32)
    return p.astype(dt), t.astype(dt)


def _weights(visible, shape, name):
    if visible is None:
        return jnp.ones(shape)
    v = jnp.asarray(visible)
    if v.shape != shape:
        raise ValueError(f"{name}: visible must be {shape} (pred's shape without the last axis), got {tuple(v.shape)}")
    return (v > 0).astype(jnp.float32)


def mpjpe_2d(pred: ArrayLike, target: ArrayLike, visible: ArrayLike | None = None) -> jax.Array:
    """Mean Euclidean error over the (visible) joints, `[...]`. NaN where none is visible."""
    p, t = _pair(pred, target, 2, "mpjpe_2d")
    w = _weights(visible, p.shape[:-1], "mpjpe_2d")
    e = jnp.linalg.norm(p - t, axis=-1)
    n = w.sum(-1)
    return jnp.where(n > 0, (e * w).sum(-1) / jnp.where(n > 0, n, 1.0), jnp.nan)


def pck(pred: ArrayLike, target: ArrayLike, visible: ArrayLike | None = None, threshold: float = 0.3,
        ref: tuple[int, int] = (8, 3)) -> jax.Array:
    """`[..., K]`: 1.0 where the error is below `threshold` x the target's distance between joints
    `ref` (default R_Shoulder-L_Hip, the torso), else 0.0; NaN for invisible joints."""
    p, t = _pair(pred, target, 2, "pck")
    K = p.shape[-2]
    if not all(0 <= r < K for r in ref):
        raise ValueError(f"pck: ref joints {ref} out of range for {K} joints")
    w = _weights(visible, p.shape[:-1], "pck")
    size = jnp.linalg.norm(t[..., ref[0], :] - t[..., ref[1], :], axis=-1)[..., None]
    ok = (jnp.linalg.norm(p - t, axis=-1) < threshold * size).astype(jnp.float32)
    return jnp.where(w > 0, ok, jnp.nan)


def pckh(pred: ArrayLike, target: ArrayLike, visible: ArrayLike | None = None, threshold: float = 0.5) -> jax.Array:
    """PCK normalised by the Head(top)-Thorax length (joints 13 and 12), as SLP's code."""
    return pck(pred, target, visible, threshold, ref=(13, 12))


def _centre(x, root):
    if root is None:
        return x
    idx = (root,) if isinstance(root, int) else tuple(root)
    return x - jnp.mean(x[..., idx, :], axis=-2, keepdims=True)


def mpjpe_3d(pred: ArrayLike, target: ArrayLike, root=(2, 3)) -> jax.Array:
    """Mean joint distance `[...]` after aligning the mean of the `root` joints."""
    p, t = _pair(pred, target, 3, "mpjpe_3d")
    return jnp.mean(jnp.linalg.norm(_centre(p, root) - _centre(t, root), axis=-1), -1)


def procrustes_align(pred: ArrayLike, target: ArrayLike) -> jax.Array:
    """`pred [..., N, 3]` aligned onto `target` by the least-squares similarity transform
    (Umeyama: rotation with det +1, isotropic scale, translation)."""
    p, t = _pair(pred, target, 3, "procrustes_align")
    mp, mt = p.mean(-2, keepdims=True), t.mean(-2, keepdims=True)
    x, y = p - mp, t - mt
    cov = jnp.einsum("...ni,...nj->...ij", y, x)  # [..., 3, 3] = Y^T X
    u, s, vt = jnp.linalg.svd(cov)
    d = jnp.sign(jnp.linalg.det(u @ vt))
    fix = jnp.concatenate([jnp.ones(d.shape + (2,)), d[..., None]], -1)
    r = u @ (fix[..., :, None] * vt)  # rotation taking x to y
    var = jnp.sum(x * x, axis=(-2, -1))
    scale = jnp.sum(s * fix, -1) / jnp.maximum(var, 1e-12)
    return scale[..., None, None] * jnp.einsum("...ij,...nj->...ni", r, x) + mt


def pa_mpjpe(pred: ArrayLike, target: ArrayLike) -> jax.Array:
    """Mean joint distance `[...]` after a per-example similarity Procrustes alignment."""
    p, t = _pair(pred, target, 3, "pa_mpjpe")
    return jnp.mean(jnp.linalg.norm(procrustes_align(p, t) - t, axis=-1), -1)


def pve_t_sc(model, pred_betas: ArrayLike, target_betas: ArrayLike) -> jax.Array:
    """STRAPS' PVE-T-SC `[...]`: both zero-pose meshes centred on their vertex means, the
    prediction scaled to the target's RMS radius, then the mean per-vertex distance."""
    pb, tb = jnp.asarray(pred_betas, jnp.float32), jnp.asarray(target_betas, jnp.float32)
    if pb.shape != tb.shape or pb.ndim < 1:
        raise ValueError(f"pve_t_sc: pred_betas and target_betas must be [..., S] of one shape, got "
                         f"{tuple(pb.shape)} and {tuple(tb.shape)}")
    lead = pb.shape[:-1]
    zero = jnp.zeros(lead + (model.num_joints, 3), jnp.float32)
    vp = smpl.forward(model, pb, zero).vertices
    vt = smpl.forward(model, tb, zero).vertices
    vp = vp - vp.mean(-2, keepdims=True)
    vt = vt - vt.mean(-2, keepdims=True)
    rp = jnp.sqrt(jnp.mean(jnp.sum(vp * vp, -1), -1))
    rt = jnp.sqrt(jnp.mean(jnp.sum(vt * vt, -1), -1))
    vp = vp * (rt / jnp.maximum(rp, 1e-12))[..., None, None]
    return jnp.mean(jnp.linalg.norm(vp - vt, axis=-1), -1)


# --------------------------------------------------------------------------- means


LIMB_JOINTS = 12  # the paper's PCK tables (its Table 4) list the first 12 joints: not the neck and head top


def keypoint_errors(keypoints: ArrayLike, target: ArrayLike) -> dict:
    """Per example `[N]`, all 14 joints (SLP labels occluded ones too): `mpjpe_px`, and
    `pck03` (the share of joints within 0.3 torso lengths); `pck03_limbs`, the same over the
    paper's Table 4 subset (the first 12 joints, `LIMB_JOINTS`)."""
    hits = pck(keypoints, target, threshold=0.3)
    return {"mpjpe_px": np.asarray(mpjpe_2d(keypoints, target)), "pck03": np.asarray(jnp.mean(hits, -1)),
            "pck03_limbs": np.asarray(jnp.mean(hits[..., :LIMB_JOINTS], -1))}


def per_cover(values: dict, cover: ArrayLike, reduce=np.mean) -> dict:
    """`{name: [N, ...]}` and `cover [N]` (indices into COVERS) -> `{"all": {name: mean,
    "frames": N}, "<cover>": {...}}` for the covers present; `reduce` the mean (e.g.
    `np.nanmean`), over every axis."""
    cover = np.asarray(cover)
    res = {}
    for c, sel in (("all", np.ones(len(cover), bool)), *[(n, cover == i) for i, n in enumerate(COVERS)]):
        if sel.any():
            res[c] = {k: float(reduce(np.asarray(v)[sel])) for k, v in values.items()}
            res[c]["frames"] = int(sel.sum())
    return res


def summarise_keypoints(err: dict, cover: ArrayLike, prefix: str = "") -> dict:
    """`keypoint_errors`' output -> the flat means the training logs: `{prefix}mpjpe_px`,
    `{prefix}pck03` and `{prefix}mpjpe_px/<cover>`."""
    groups = per_cover(err, cover)
    res = {f"{prefix}mpjpe_px": groups["all"]["mpjpe_px"], f"{prefix}pck03": groups["all"]["pck03"]}
    res.update({f"{prefix}mpjpe_px/{c}": g["mpjpe_px"] for c, g in groups.items() if c != "all"})
    return res
