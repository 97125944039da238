"""Self-supervised mesh regressor: keypoint heatmaps -> SMPL pose, shape and camera.

Letters: B batch, H/W heatmap height/width (multiples of 32, e.g. 64),
K heatmap channels (14 keypoints, plus any extra inputs such as a depth
crop), J = 24 SMPL joints, S = 10 betas.

A ResNet trunk (ResNet-18 by default, any input channels) is pooled to a
feature vector; iterative error feedback (HMR; 3 steps) refines
`theta = [6D rotations (J*6), betas (S), camera (3)]` starting from a mean
(`init_*`): each step feeds `[features, theta]` through two 1024-unit
layers with dropout and adds the predicted correction.

Rotations are 6D (Zhou et al.; the first two matrix columns, see
`smpl.rotations`). The camera is **weak perspective** on the crop, HMR/SPIN
style: `cam = (s, tx, ty)` maps a point X of the body, in the camera's
axes, to normalised crop coordinates `s * (X[:2] + (tx, ty))` in [-1, 1]
(pixel `u = (x + 1) / 2 * size`); `weak_perspective_to_translation`
converts it to a perspective camera translation for a given focal length.

The default initial root rotation is pi about x: a body standing in SMPL's
frame (y up) seen by an OpenCV camera (y down) whose z axis runs from the
camera to the body's front, i.e. a supine patient under a ceiling camera.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from smpl.rotations import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_rot6d, rot6d_to_matrix
from patient_jax.models.resnet import ResNet18, ResNetTiny

__all__ = ["MeshRegressor", "MeshRegressorTiny", "weak_perspective_to_translation", "default_init_pose"]


def default_init_pose(num_joints: int = 24) -> np.ndarray:
    """`[J, 3]` axis-angle: zeros, root pi about x (see the module docstring)."""
    pose = np.zeros((num_joints, 3), np.float32)
    pose[0, 0] = np.pi
    return pose


def weak_perspective_to_translation(cam: ArrayLike, focal: float, size: float) -> jax.Array:
    """`cam [..., 3] = (s, tx, ty)` -> camera translation `[..., 3]` for a pinhole camera
    with focal length `focal` (pixels) on a `size`-pixel crop centred on the principal point:
    `(tx, ty, 2 * focal / (size * s))` (SPIN's conversion)."""
    cam = jnp.asarray(cam)
    if cam.shape[-1:] != (3,):
        raise ValueError(f"weak_perspective_to_translation: expected cam [..., 3], got {tuple(cam.shape)}")
    s = cam[..., 0]
    return jnp.stack([cam[..., 1], cam[..., 2], 2.0 * focal / (size * s + 1e-9)], -1)


class MeshRegressor(nn.Module):
    """`__call__(x [B, H, W, K], train) -> (out, aux)`.

    out: rotmat [B, J, 3, 3], pose [B, J*3] (axis-angle), rot6d [B, J, 6],
    betas [B, S], cam [B, 3] (weak perspective). aux: "features" [B, C] and
    "iterations", a tuple of `num_iters` dicts (rot6d, betas, cam) of every step.
    `pose`/`rotmat` and `betas` go straight into `smpl.forward`.
    """

    backbone: nn.Module | None = None  # default: ResNet18(dtype=dtype)
    num_joints: int = 24
    num_betas: int = 10
    num_iters: int = 3
    hidden: int = 1024
    dropout: float = 0.5
    init_pose: Sequence[Sequence[float]] | None = None  # [J, 3] axis-angle; None: default_init_pose
    init_betas: Sequence[float] | None = None  # None: zeros
    init_cam: Sequence[float] = (0.9, 0.0, 0.0)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[dict, dict]:
        if x.ndim != 4:
            raise ValueError(f"MeshRegressor: expected heatmaps [B, H, W, K], got shape {tuple(x.shape)}")
        J, S = self.num_joints, self.num_betas
        backbone = self.backbone if self.backbone is not None else ResNet18(dtype=self.dtype, name="backbone")
        _, baux = backbone(x, train)
        feats = baux["pooled"].astype(jnp.float32)
        B = x.shape[0]
        pose0 = np.asarray(self.init_pose if self.init_pose is not None else default_init_pose(J), np.float32)
        if pose0.shape != (J, 3):
            raise ValueError(f"MeshRegressor: init_pose must be [{J}, 3] axis-angle, got {pose0.shape}")
        betas0 = np.zeros(S, np.float32) if self.init_betas is None else np.asarray(self.init_betas, np.float32)
        if betas0.shape != (S,):
            raise ValueError(f"MeshRegressor: init_betas must have {S} entries, got {betas0.shape}")
        rot0 = matrix_to_rot6d(axis_angle_to_matrix(jnp.asarray(pose0))).reshape(-1)
        theta0 = jnp.concatenate([rot0, jnp.asarray(betas0), jnp.asarray(self.init_cam, jnp.float32)])
        theta = jnp.broadcast_to(theta0, (B, theta0.size))
        fc1 = nn.Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32, name="fc1")
        fc2 = nn.Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32, name="fc2")
        # small final layer: the first steps start near the mean (HMR / SPIN use gain 0.01)
        dec = nn.Dense(theta0.size, dtype=self.dtype, param_dtype=jnp.float32, name="decoder",
                       kernel_init=nn.initializers.variance_scaling(1e-4, "fan_avg", "uniform"))
        drop = nn.Dropout(self.dropout, deterministic=not train)
        iters = []
        for _ in range(self.num_iters):
            h = jnp.concatenate([feats, theta], -1)
            h = drop(nn.relu(fc1(h)))
            h = drop(nn.relu(fc2(h)))
            theta = theta + dec(h).astype(jnp.float32)
            iters.append({"rot6d": theta[:, : J * 6].reshape(B, J, 6), "betas": theta[:, J * 6: J * 6 + S],
                          "cam": theta[:, J * 6 + S:]})
        last = iters[-1]
        rotmat = rot6d_to_matrix(last["rot6d"])
        out = {"rotmat": rotmat, "pose": matrix_to_axis_angle(rotmat).reshape(B, J * 3), "rot6d": last["rot6d"],
               "betas": last["betas"], "cam": last["cam"]}
        return out, {"features": feats, "iterations": tuple(iters)}


def MeshRegressorSmall(**kw) -> MeshRegressor:
    """The shipped weights' regressor: a half-width ResNet-18 trunk (widths 32-256) and 512
    hidden units, 3.4 M parameters against the full one's 13 M."""
    dtype = kw.get("dtype", jnp.float32)
    return MeshRegressor(backbone=ResNet18(width=32, dtype=dtype), hidden=kw.pop("hidden", 512), **kw)


def MeshRegressorTiny(**kw) -> MeshRegressor:
    """A small regressor for tests (tiny ResNet trunk, 64 hidden units)."""
    dtype = kw.get("dtype", jnp.float32)
    return MeshRegressor(backbone=ResNetTiny(dtype=dtype), hidden=kw.pop("hidden", 64), **kw)


REGRESSOR_ARCHS = {"resnet18": MeshRegressor, "small": MeshRegressorSmall, "tiny": MeshRegressorTiny}


def regressor(arch: str = "resnet18", **kw) -> MeshRegressor:
    """The mesh regressor by its architecture name (`REGRESSOR_ARCHS`: "resnet18", the
    paper's; "small", the shipped weights'; "tiny", for tests)."""
    if arch not in REGRESSOR_ARCHS:
        raise ValueError(f"regressor: arch must be one of {sorted(REGRESSOR_ARCHS)}, got {arch!r}")
    return REGRESSOR_ARCHS[arch](**kw)
