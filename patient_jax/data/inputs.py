"""The networks' input normalisation, one function per modality for training and `predict`.

Letters: B batch, H x W an image.

- `network_rgb(rgb01)`: `[..., 3]` in [0, 1] -> ImageNet-normalised.
- `network_depth(depth_m)`: `[B, H, W, 1]` metres (0 = missing) -> height above the
  crop's median surface in units of `DEPTH_UNIT` m (`(median - d) / 0.25`), missing pixels 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "DEPTH_UNIT", "network_rgb", "network_depth"]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)


IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


DEPTH_UNIT = 0.25  # metres per unit of the depth network input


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
