"""The networks' input normalisation, one function per modality for training and `predict`.

Letters: B batch, H x W an image.

- `network_rgb(rgb01)`: `[..., 3]` in [0, 1] -> ImageNet-normalised.
- `network_height(height, valid)` (`depth_input="table"`, the default): `[B, H, W, 1]` metres
  above the fitted mattress plane (`geometry.table.table_height`) and the validity mask ->
  `[B, H, W, 2]`: the height clipped to `HEIGHT_RANGE`, in units of `DEPTH_UNIT` m (0 where
  missing), and the validity channel (1 valid, 0 missing or outside the frame).
- `network_depth(depth_m)` (`depth_input="median"`, the v1 weights): `[B, H, W, 1]` metres
  (0 = missing) -> height above the crop's median surface, `(median - d) / 0.25`, missing 0.
- `depth_channels(depth_input)`: the depth network's input channels (2 or 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "DEPTH_UNIT", "HEIGHT_RANGE", "DEPTH_INPUTS", "network_rgb",
           "network_depth", "network_height", "depth_channels", "check_depth_input"]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)


IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


DEPTH_UNIT = 0.25  # metres per unit of the depth network input
HEIGHT_RANGE = (-0.3, 1.0)  # metres above the mattress plane the depth network sees (the floor reads -0.3)
DEPTH_INPUTS = ("table", "median")  # the depth network's input: height above the table, or above the crop's median


def check_depth_input(depth_input: str, what: str) -> str:
    if depth_input not in DEPTH_INPUTS:
        raise ValueError(f"{what}: depth_input must be one of {DEPTH_INPUTS}, got {depth_input!r}")
    return depth_input


def depth_channels(depth_input: str) -> int:
    """The depth network's input channels: 2 (height, validity) for "table", 1 for "median"."""
    return 2 if check_depth_input(depth_input, "depth_channels") == "table" else 1


def network_rgb(rgb01: jax.Array) -> jax.Array:
    """`[..., 3]` RGB in [0, 1] -> ImageNet-normalised float32."""
    return (jnp.asarray(rgb01, jnp.float32) - IMAGENET_MEAN) / IMAGENET_STD


def network_depth(depth: jax.Array) -> jax.Array:
    """`[B, H, W, 1]` depth in metres (0 = missing) -> `(median - d) / 0.25` over each image's
    valid pixels (height above the median surface), 0 where missing."""
    d = jnp.asarray(depth, jnp.float32)
    valid = d > 0
    med = jnp.nanmedian(jnp.where(valid, d, jnp.nan), axis=(1, 2, 3), keepdims=True)
    med = jnp.where(jnp.isfinite(med), med, 0.0)
    return jnp.where(valid, (med - d) / DEPTH_UNIT, 0.0)


def network_height(height: jax.Array, valid: jax.Array) -> jax.Array:
    """`height [..., 1]` metres above the mattress plane and `valid [..., 1]` (bool or 0/1) ->
    `[..., 2]`: `clip(height, *HEIGHT_RANGE) / DEPTH_UNIT` (0 where invalid) and the validity."""
    v = (jnp.asarray(valid) > 0).astype(jnp.float32)
    h = jnp.clip(jnp.asarray(height, jnp.float32), HEIGHT_RANGE[0], HEIGHT_RANGE[1]) / DEPTH_UNIT
    return jnp.concatenate([h * v, v], -1)
