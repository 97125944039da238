"""Losses of the four experiments, and the mesh regressor's camera-frame targets.

Letters: B batch, h heatmap size, K = 14 keypoints, J = 24 joints, S = 10 betas, V vertices.

- `heatmap_mse(pred [B, h, h, K], target, weights [B, K])`: HRNet's joints MSE,
  `0.5 * mean_{b,y,x,k} w_bk (pred - target)^2`.
- `heatmap_cross_entropy(logits, target, weights)`: spatial softmax cross-entropy against
  the normalised target (the `head="softmax"` detectors).
- `camera_frame_targets(pair)`: the regressor learns the root orientation in the crop
  camera's frame (what the heatmaps show; HMR/SPIN): `R_root_cam = cam_R @ R_root`.
  The pairs and `synth.npz` store the root in the table frame.
- `weak_perspective(points [B, N, 3], cam [B, 3], h)`: `cam = (s, tx, ty)` takes a point X
  (camera axes, any origin) to normalised crop coordinates `s * (X_xy + t)` in [-1, 1] and
  to heatmap px `(n + 1) / 2 * h - 0.5` (pixel centres at integers).
- `fit_weak_perspective(points, keypoints2d, visible, h)`: the least-squares camera.
- `regressor_losses(model, out, targets, weights, h)`: vertices and joints (root-centred,
  through the differentiable SMPL), 2D keypoint reprojection, rotation matrices, betas.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

import smpl
from smpl.rotations import matrix_to_axis_angle, matrix_to_rot6d

__all__ = ["heatmap_mse", "heatmap_cross_entropy", "camera_frame_targets", "weak_perspective", "fit_weak_perspective",
           "regressor_losses"]


def heatmap_mse(pred: ArrayLike, target: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """`0.5 * mean(w * (pred - target)^2)` over batch, pixels and joints (weights `[B, K]`)."""
    p, t = jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32)
    if p.shape != t.shape or p.ndim != 4:
        raise ValueError(f"heatmap_mse: expected pred and target [B, h, w, K] of one shape, got "
                         f"{tuple(p.shape)} and {tuple(t.shape)}")
    w = jnp.ones((p.shape[0], p.shape[-1])) if weights is None else jnp.asarray(weights, jnp.float32)
    if w.shape != (p.shape[0], p.shape[-1]):
        raise ValueError(f"heatmap_mse: weights must be [B, K] = {(p.shape[0], p.shape[-1])}, got {tuple(w.shape)}")
    return 0.5 * jnp.mean(w[:, None, None, :] * (p - t) ** 2)


def heatmap_cross_entropy(logits: ArrayLike, target: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """Spatial cross-entropy: per example and joint, `-sum_yx q log softmax(logits)` with
    `q = target / sum(target)` (the Gaussian made a distribution), weighted by `weights [B, K]`
    and averaged over batch and joints. Unlike the MSE it cannot be lowered by predicting zero
    everywhere, which is where MSE heatmap training sits for its first thousands of steps."""
    z, t = jnp.asarray(logits, jnp.float32), jnp.asarray(target, jnp.float32)
    if z.shape != t.shape or z.ndim != 4:
        raise ValueError(f"heatmap_cross_entropy: expected logits and target [B, h, w, K] of one shape, got "
                         f"{tuple(z.shape)} and {tuple(t.shape)}")
    w = jnp.ones((z.shape[0], z.shape[-1])) if weights is None else jnp.asarray(weights, jnp.float32)
    if w.shape != (z.shape[0], z.shape[-1]):
        raise ValueError(f"heatmap_cross_entropy: weights must be [B, K] = {(z.shape[0], z.shape[-1])}, got "
                         f"{tuple(w.shape)}")
    logp = jax.nn.log_softmax(z.reshape(z.shape[0], -1, z.shape[-1]), axis=1)
    q = t.reshape(logp.shape)
    q = q / jnp.maximum(jnp.sum(q, axis=1, keepdims=True), 1e-12)
    return jnp.mean(w * -jnp.sum(q * logp, axis=1))


def camera_frame_targets(pair: dict) -> dict:
    """The pair's pose with the root rotation in the crop camera's frame.

    `pair`: `rotmat [..., J, 3, 3]` (root in the table frame), `cam_R [..., 3, 3]`
    (table -> camera). Returns `rotmat`, `rot6d [..., J, 6]`, `pose [..., J, 3]` with joint 0
    replaced by `cam_R @ R_root`; the other joints are relative rotations and unchanged."""
    rot = jnp.asarray(pair["rotmat"])
    cam_r = jnp.asarray(pair["cam_R"])
    root = cam_r @ rot[..., 0, :, :]
    rot = jnp.concatenate([root[..., None, :, :], rot[..., 1:, :, :]], axis=-3)
    return {"rotmat": rot, "rot6d": matrix_to_rot6d(rot), "pose": matrix_to_axis_angle(rot)}


def weak_perspective(points: ArrayLike, cam: ArrayLike, heatmap_size: int) -> jax.Array:
    """`points [..., N, 3]`, `cam [..., 3] = (s, tx, ty)` -> heatmap px `[..., N, 2]`."""
    x, c = jnp.asarray(points), jnp.asarray(cam)
    n = c[..., None, 0:1] * (x[..., :2] + c[..., None, 1:3])
    return (n + 1.0) * 0.5 * heatmap_size - 0.5


def fit_weak_perspective(points: ArrayLike, keypoints2d: ArrayLike, visible: ArrayLike,
                         heatmap_size: int) -> jax.Array:
    """The `cam [..., 3]` whose `weak_perspective` of `points [..., N, 3]` best fits
    `keypoints2d [..., N, 2]` (heatmap px) over the visible points (linear least squares)."""
    x, k, v = jnp.asarray(points), jnp.asarray(keypoints2d), jnp.asarray(visible, jnp.float32)
    n = (k + 0.5) / heatmap_size * 2.0 - 1.0
    # n = s X + (s t): unknowns a = (s, s tx, s ty)
    ones, zeros = jnp.ones_like(x[..., 0]), jnp.zeros_like(x[..., 0])
    ax = jnp.stack([x[..., 0], ones, zeros], -1)
    ay = jnp.stack([x[..., 1], zeros, ones], -1)
    a = jnp.concatenate([ax, ay], -2) * jnp.concatenate([v, v], -1)[..., None]
    b = jnp.concatenate([n[..., 0], n[..., 1]], -1) * jnp.concatenate([v, v], -1)
    ata = jnp.einsum("...ni,...nj->...ij", a, a) + 1e-9 * jnp.eye(3)
    atb = jnp.einsum("...ni,...n->...i", a, b)
    sol = jnp.linalg.solve(ata, atb[..., None])[..., 0]
    s = sol[..., 0]
    return jnp.stack([s, sol[..., 1] / s, sol[..., 2] / s], -1)


def _body(model, betas, rotmat, vertex_stride, with_vertices=True):
    if not with_vertices:  # no vertex term: skin only the keypoint vertices (smpl's fast path)
        j, kp = smpl.joints_and_keypoints(model, betas, rotmat)
        root = j[..., :1, :]
        return None, j - root, kp - root
    out = smpl.forward(model, betas, rotmat)
    kp = smpl.keypoints(model, out)
    root = out.joints[..., :1, :]
    return out.vertices[..., ::vertex_stride, :] - root, out.joints - root, kp - root


def regressor_losses(model: smpl.BodyModel, out: dict, targets: dict, weights: dict, heatmap_size: int,
                     vertex_stride: int = 1) -> tuple[jax.Array, dict]:
    """The mesh regressor's loss and its terms.

    out: the regressor's `rotmat [B, J, 3, 3]`, `betas [B, S]`, `cam [B, 3]`.
    targets: `rotmat` (camera-frame root, `camera_frame_targets`), `betas`, `keypoints2d [B, K, 2]`
    (heatmap px), `visible [B, K]`.
    weights: `vertices`, `joints3d`, `keypoints2d`, `rotmat`, `betas`.
    Vertices and joints are compared root-centred (pelvis at the origin), in metres; the 2D
    term in normalised crop units. A vertex weight of 0 skips the mesh (only the keypoint
    vertices are skinned) and reports the vertex term as 0."""
    # one SMPL pass over [prediction; target] (one graph to compile); no gradient to the target
    B = out["betas"].shape[0]
    betas = jnp.concatenate([out["betas"], jax.lax.stop_gradient(jnp.asarray(targets["betas"], out["betas"].dtype))])
    rot = jnp.concatenate([out["rotmat"], jax.lax.stop_gradient(jnp.asarray(targets["rotmat"], out["rotmat"].dtype))])
    with_v = float(weights["vertices"]) != 0.0
    v, j, k = _body(model, betas, rot, vertex_stride, with_v)
    pj, pk = j[:B], k[:B]
    tj = jax.lax.stop_gradient(j[B:])
    p2 = weak_perspective(pk, out["cam"], heatmap_size)
    vis = jnp.asarray(targets["visible"], jnp.float32)
    d2 = jnp.sum(((p2 - targets["keypoints2d"]) * 2.0 / heatmap_size) ** 2, -1)
    terms = {
        "vertices": (jnp.mean(jnp.sum((v[:B] - jax.lax.stop_gradient(v[B:])) ** 2, -1)) if with_v
                     else jnp.zeros((), pj.dtype)),  # weight 0: not computed
        "joints3d": jnp.mean(jnp.sum((pj - tj) ** 2, -1)),
        "keypoints2d": jnp.sum(d2 * vis) / jnp.maximum(vis.sum(), 1.0),
        "rotmat": jnp.mean((out["rotmat"] - targets["rotmat"]) ** 2),
        "betas": jnp.mean((out["betas"] - targets["betas"]) ** 2),
    }
    loss = sum(weights[k] * v for k, v in terms.items())
    return loss, terms
