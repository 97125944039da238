"""What `predict` takes and gives: `PredictConfig`, `PredictParams`, `Prediction`, and the
input checks every public call of `infer` shares.

Letters: B batch, H x W the depth frame (SLP: 512 x 424), K = 14 keypoints (SLP / LSP
order), J = 24 SMPL joints, V mesh vertices.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth.slp_layout import DEPTH_K
from patient_jax.data.inputs import check_depth_input
from patient_jax.geometry.table import PLANE_BELOW, PLANE_STRIDE
from patient_jax.models.pose_hrnet import HRNET_ARCHS
from patient_jax.models.mesh_regressor import REGRESSOR_ARCHS

__all__ = ["PredictConfig", "PredictParams", "Prediction", "check_input", "TORSO"]

TORSO = (2, 3, 8, 9)  # R_Hip, L_Hip, R_Shoulder, L_Shoulder (LSP order)


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """The static part of a `PredictParams`: architectures, sizes and the patient finder."""

    input_size: int = 96  # the detectors' square input crop
    rgb_arch: str = "w18_small"
    depth_arch: str = "w18_small"
    # the depth network's input (data.inputs): "table", the height above the fitted mattress plane
    # and a validity channel; "median", the v1 weights' height above the crop's median
    depth_input: str = "table"
    head: str = "softmax"  # the detectors' HRNet head ("linear" or "softmax")
    fusion_dim: int = 128
    fusion_heads: int = 4
    fusion_grid: int = 8
    fusion_hidden: int = 128
    regressor_arch: str = "small"  # "resnet18", "small" or "tiny" (train_regressor.py's arch)
    regressor_heatmap_size: int = 64
    regressor_sigma: float = 2.0  # the regressor's input Gaussians (heatmap px)
    regressor_padding: float = 1.2  # the pairs' crop: padding x the keypoints' longest side
    # > 0: each keypoint's Gaussian has the amplitude data_synth.confidence_amplitude(confidence, this),
    # as the regressor's pairs drew from the detectors' measured confidences; 0: amplitude 1 (v1)
    regressor_conf_ref: float = 0.0
    crop_padding: float = 1.2  # the detectors' crop (CropCache's padding)
    passes: int = 2  # 1: the foreground box only; 2: refine on the keypoints' box
    body_model: str = "open"  # what `load_bundle` loads when no body model is given
    fg_height: float = 0.06  # metres above the mattress plane that count as the patient
    fg_box_scale: float = 1.1  # box side = this x the foreground's longest extent
    fg_min_fraction: float = 0.01  # foreground below this fraction of the frame: nobody there
    plane_stride: int = PLANE_STRIDE  # pixel stride of the plane fit's grid
    plane_below: float = PLANE_BELOW  # metres: the plane's refits keep what lies up to this far below the last fit
    depth_window: int = 7  # px: the median window of the depth under a torso keypoint

    def __post_init__(self):
        if self.input_size % 32:
            raise ValueError(f"PredictConfig: input_size must be a multiple of 32, got {self.input_size}")
        check_depth_input(self.depth_input, "PredictConfig")
        if self.passes not in (1, 2):
            raise ValueError(f"PredictConfig: passes must be 1 or 2, got {self.passes}")
        if self.head not in ("linear", "softmax"):
            raise ValueError(f"PredictConfig: head must be 'linear' or 'softmax', got {self.head!r}")
        if self.regressor_arch not in REGRESSOR_ARCHS:
            raise ValueError(f"PredictConfig: regressor_arch must be one of {sorted(REGRESSOR_ARCHS)}, got "
                             f"{self.regressor_arch!r}")
        for name in ("rgb_arch", "depth_arch"):
            if getattr(self, name) not in HRNET_ARCHS:
                raise ValueError(f"PredictConfig: {name} must be one of {sorted(HRNET_ARCHS)}, got "
                                 f"{getattr(self, name)!r}")


@flax.struct.dataclass
class PredictParams:
    """Everything `predict` needs: `rgb`, `depth`, `fusion`, `regressor` (Flax variables),
    `body` (an `smpl.BodyModel`), and the static `config`."""

    rgb: Any
    depth: Any
    fusion: Any
    regressor: Any
    body: smpl.BodyModel
    config: PredictConfig = flax.struct.field(pytree_node=False, default=PredictConfig())


@flax.struct.dataclass
class Prediction:
    """`predict`'s output; px in the input frame, metres in the depth camera's frame.

    keypoints [B, K, 2] fused (DARK), confidence [B, K] in [0, 1], keypoints_rgb and
    keypoints_depth [B, K, 2] (each branch alone, on the same crop), score [B]
    (P(RGB is more reliable)), box [B, 3] (x0, y0, side: the detectors' last crop),
    presence [B] (the foreground's share of `fg_min_fraction`, clipped to 1), pose [B, J, 3]
    (axis-angle; the root in the camera's axes), betas [B, 10], transl [B, 3],
    vertices [B, V, 3], joints3d [B, J, 3], keypoints3d [B, K, 3]."""

    keypoints: jax.Array
    confidence: jax.Array
    keypoints_rgb: jax.Array
    keypoints_depth: jax.Array
    score: jax.Array
    box: jax.Array
    presence: jax.Array
    pose: jax.Array
    betas: jax.Array
    transl: jax.Array
    vertices: jax.Array
    joints3d: jax.Array
    keypoints3d: jax.Array


def check_input(rgbd, intrinsics, what: str = "predict"):
    """`rgbd [H, W, 4]` or `[B, H, W, 4]` (RGB in [0, 1] or 0-255, depth in metres, 0 = missing)
    and `intrinsics` (`[3, 3]`, `[B, 3, 3]` or None: SLP's) -> `(rgbd [B, H, W, 4] float32 with
    RGB in [0, 1], K [B, 3, 3], batched)`; a ValueError naming `what` for anything else."""
    x = np.asarray(rgbd) if not isinstance(rgbd, jax.Array) else rgbd
    if x.ndim not in (3, 4):
        raise ValueError(f"{what}: expected rgbd [H, W, 4] or [B, H, W, 4], got shape {tuple(x.shape)}")
    if x.shape[-1] != 4:
        raise ValueError(f"{what}: expected 4 channels (RGB registered to the depth frame, then depth in "
                         f"metres), got {x.shape[-1]} in shape {tuple(x.shape)}")
    batched = x.ndim == 4
    if not batched:
        x = x[None]
    if min(x.shape[1:3]) < 32:
        raise ValueError(f"{what}: the frame must be at least 32 x 32 px, got {tuple(x.shape[1:3])}")
    if x.dtype == np.uint8:
        raise ValueError(f"{what}: a uint8 rgbd array cannot hold depth in metres; pass float32 with RGB "
                         "as uint8 values (0-255) or floats in [0, 1]")
    # checked and scaled on the host, so that a caller may trace through (refine_loss under jax.jit
    # or jax.grad with the frame a constant); a traced rgbd cannot be checked and is refused here
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{what}: rgbd must be a concrete array (its values are checked), not a traced one; "
                         "close over the frame instead of passing it through a transformation")
    x = np.asarray(x, np.float32)
    depth = x[..., 3]
    if not np.all(np.isfinite(depth)):
        raise ValueError(f"{what}: depth (channel 3) has non-finite values; mark missing depth with 0")
    if np.any(depth < 0):
        raise ValueError(f"{what}: depth (channel 3) must be metres >= 0 (0 = missing), got a minimum of "
                         f"{depth.min():.3g}")
    empty = [i for i in range(len(depth)) if not np.any(depth[i] > 0)]
    if empty:
        raise ValueError(f"{what}: all depth is missing (0) in frame(s) {empty}")
    rgb = x[..., :3]
    if not np.all(np.isfinite(rgb)):
        raise ValueError(f"{what}: RGB (channels 0-2) has non-finite values")
    if rgb.min() < 0 or rgb.max() > 255:
        raise ValueError(f"{what}: RGB must be in [0, 1] (floats) or [0, 255] (uint8 values), got "
                         f"[{rgb.min():.3g}, {rgb.max():.3g}]")
    if rgb.max() > 1.0:  # uint8 values in a float array
        x = np.concatenate([rgb / np.float32(255.0), x[..., 3:]], -1)
    B = x.shape[0]
    K = DEPTH_K if intrinsics is None else np.asarray(intrinsics, np.float32)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"{what}: intrinsics must be [3, 3] or [B, 3, 3] with B = {B}, got {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise ValueError(f"{what}: intrinsics must be finite with positive focal lengths")
    return jnp.asarray(x), jnp.asarray(K), batched
