"""The facing head: which way the patient's head faces, from an RGB-D crop around it.

Letters: B batch, P the crop's side (px), C input channels.

`FacingNet(crops [B, P, P, C]) -> (facing [B], aux)`: a small CNN (three stride-2 3x3
convolutions, ReLU, a global mean, two dense layers) whose output, in (-1, 1) by a tanh, is
the cosine between the head's forward direction (the face's) and the table's normal (up, to
the camera): 1 face up (supine), -1 face down (prone), 0 to the side. The inputs are
`infer.facing.head_crop`'s channels (RGB, the depth about the crop's median, its validity).
Under a cover the head is what stays bare: the face against the hair at the back of the
head tells a supine patient from a prone one, which the 2D keypoints of a mirrored body
cannot. aux: "features" `[B, 2 * width]`, the last layer before the output.

`facing_loss(pred, target)`: the mean squared error.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["FacingNet", "FacingNetSmall", "FacingNetTiny", "facing_loss"]


class FacingNet(nn.Module):
    width: int = 16  # channels of the first convolution (x2, x4 at the two coarser levels)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: ArrayLike) -> tuple[jax.Array, dict]:
        x = jnp.asarray(x, self.dtype)
        if x.ndim != 4 or x.shape[1] < 8 or x.shape[2] < 8:
            raise ValueError(f"FacingNet: expected crops [B, P, P, C] with P >= 8, got {x.shape}")
        w = self.width
        conv = functools.partial(nn.Conv, kernel_size=(3, 3), padding="SAME", dtype=self.dtype)
        h = nn.relu(conv(w, name="conv0")(x))
        h = nn.relu(conv(w, strides=(2, 2), name="down1")(h))
        h = nn.relu(conv(2 * w, strides=(2, 2), name="down2")(h))
        h = nn.relu(conv(4 * w, strides=(2, 2), name="down3")(h))
        f = nn.relu(nn.Dense(2 * w, dtype=self.dtype, name="hidden")(jnp.mean(h, (1, 2))))
        out = jnp.tanh(nn.Dense(1, dtype=self.dtype, name="output")(f)[:, 0])
        return out.astype(jnp.float32), {"features": f}


FacingNetSmall = functools.partial(FacingNet, width=16)
FacingNetTiny = functools.partial(FacingNet, width=4)


def facing_loss(pred: ArrayLike, target: ArrayLike) -> jax.Array:
    """`pred [B]`, `target [B]` (cosines) -> the mean squared error (a scalar)."""
    return jnp.mean((jnp.asarray(pred, jnp.float32) - jnp.asarray(target, jnp.float32)) ** 2)
