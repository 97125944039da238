"""The surface head: what each depth sample over the patient's box sees.

Letters: B batch, G the sample grid's side, C input channels, S = 3 surfaces
(`data_synth.slp_layout.SURFACES`: 0 other (mattress, pillow, bed, room), 1 the body seen
directly, 2 a cover).

`SurfaceNet(inputs [B, G, G, C]) -> (logits [B, G, G, S], aux)`: a small U-Net (two
stride-2 levels, 3x3 convolutions, ReLU, skip connections), so that every sample sees about
a fifth of the box around it: enough for a cover's edge, its drape to the mattress, or a
limb's outline. The inputs are `infer.surfaces.surface_inputs`' channels (RGB, the height
above the table, depth validity, the mesh's silhouette). aux: "features" `[B, G, G, width]`,
the last layer before the classifier.

`surface_loss(logits, labels, weights)`: the weighted mean cross-entropy over the samples.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.typing import ArrayLike

__all__ = ["SurfaceNet", "SurfaceNetSmall", "SurfaceNetTiny", "surface_loss", "NUM_SURFACES"]

NUM_SURFACES = 3


class SurfaceNet(nn.Module):
    width: int = 16  # channels at full resolution (x2, x3 at the two coarser levels)
    num_classes: int = NUM_SURFACES
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: ArrayLike) -> tuple[jax.Array, dict]:
        x = jnp.asarray(x, self.dtype)
        if x.ndim != 4 or x.shape[1] % 4 or x.shape[2] % 4:
            raise ValueError(f"SurfaceNet: expected inputs [B, G, G, C] with G a multiple of 4, got {x.shape}")
        w = self.width
        conv = functools.partial(nn.Conv, kernel_size=(3, 3), padding="SAME", dtype=self.dtype)
        s1 = nn.relu(conv(w, name="enc1b")(nn.relu(conv(w, name="enc1a")(x))))
        s2 = nn.relu(conv(2 * w, strides=(2, 2), name="down1")(s1))
        s2 = nn.relu(conv(2 * w, name="enc2")(s2))
        s3 = nn.relu(conv(3 * w, strides=(2, 2), name="down2")(s2))
        s3 = nn.relu(conv(3 * w, kernel_dilation=(2, 2), name="enc3")(s3))

        def up(a, b):
            B, h, ww, c = a.shape
            a = jax.image.resize(a, (B, 2 * h, 2 * ww, c), "nearest")
            return jnp.concatenate([a, b], -1)

        u2 = nn.relu(conv(2 * w, name="dec2")(up(s3, s2)))
        f = nn.relu(conv(w, name="dec1")(up(u2, s1)))
        logits = nn.Conv(self.num_classes, (1, 1), dtype=self.dtype, name="classifier")(f)
        return logits.astype(jnp.float32), {"features": f}


SurfaceNetSmall = functools.partial(SurfaceNet, width=16)
SurfaceNetTiny = functools.partial(SurfaceNet, width=4)


def surface_loss(logits: ArrayLike, labels: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """`logits [..., S]`, integer `labels [...]`, `weights [...]` (default 1) -> the weighted
    mean cross-entropy (a scalar)."""
    ce = optax.softmax_cross_entropy_with_integer_labels(jnp.asarray(logits, jnp.float32), jnp.asarray(labels))
    w = jnp.ones_like(ce) if weights is None else jnp.asarray(weights, jnp.float32)
    return jnp.sum(ce * w) / jnp.maximum(jnp.sum(w), 1e-6)
