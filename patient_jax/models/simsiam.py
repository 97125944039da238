"""SimSiam (Chen & He, CVPR 2021) on any backbone.

Letters: B batch, H/W image height/width, C channels, D projector width
(2048), P predictor bottleneck (512).

`SimSiam(backbone)(x1, x2)` returns `(out, aux)` with out = {"p1", "p2",
"z1", "z2"} (`[B, D]`; z is the projection, p the prediction), aux = {"view1",
"view2"}: each view's backbone aux. The backbone must return `(output, aux)` with
`aux["pooled"] [B, F]` (HRNet, ResNet here); its variables live under the
name "backbone", so `patient_jax.models.transfer_params` can move them into a
keypoint detector.

Projector: Linear(D, no bias)-BN-ReLU, Linear(D)-BN-ReLU, Linear(D)-BN
without affine; predictor: Linear(P, no bias)-BN-ReLU-Linear(D).
Loss: `-1/2 [cos(p1, sg(z2)) + cos(p2, sg(z1))]`.

Its depth views come from `patient_jax.data.augment` (`augment_depth`, `DepthAugConfig`;
re-exported by `patient_jax.models`).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from patient_jax.models.layers import batch_norm, BatchNorm

__all__ = ["SimSiam", "simsiam_loss"]


class SimSiam(nn.Module):
    backbone: nn.Module
    dim: int = 2048
    pred_dim: int = 512
    dtype: Any = jnp.float32

    def _dense(self, n, name, use_bias=False):
        return nn.Dense(n, use_bias=use_bias, dtype=self.dtype, param_dtype=jnp.float32, name=name)

    @nn.compact
    def __call__(self, x1: jax.Array, x2: jax.Array, train: bool = True) -> tuple[dict, dict]:
        if x1.shape != x2.shape:
            raise ValueError(f"SimSiam: the two views must have the same shape, got {x1.shape} and {x2.shape}")
        # the views go through the encoder one at a time (shared weights), so that batch
        # norm sees per-view statistics, as in the reference implementation
        fc1, fc2, fc3 = (self._dense(self.dim, f"proj_fc{i}") for i in (1, 2, 3))
        bn1, bn2 = (batch_norm(train, self.dtype, name=f"proj_bn{i}") for i in (1, 2))
        bn3 = BatchNorm(use_running_average=not train, affine=False, dtype=self.dtype, name="proj_bn3")
        pfc1, pbn1 = self._dense(self.pred_dim, "pred_fc1"), batch_norm(train, self.dtype, name="pred_bn1")
        pfc2 = self._dense(self.dim, "pred_fc2", use_bias=True)
        outs, auxs = [], []
        for x in (x1, x2):
            _, aux = self.backbone(x, train)
            if "pooled" not in aux:
                raise ValueError("SimSiam: the backbone's aux has no 'pooled' features")
            h = nn.relu(bn1(fc1(aux["pooled"])))
            h = nn.relu(bn2(fc2(h)))
            z = bn3(fc3(h))
            p = pfc2(nn.relu(pbn1(pfc1(z))))
            outs.append((p.astype(jnp.float32), z.astype(jnp.float32)))
            auxs.append(aux)
        out = {"p1": outs[0][0], "p2": outs[1][0], "z1": outs[0][1], "z2": outs[1][1]}
        aux = {"view1": auxs[0], "view2": auxs[1]}
        return out, aux


def _cos(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    na = jnp.sqrt(jnp.sum(a * a, -1))
    nb = jnp.sqrt(jnp.sum(b * b, -1))
    return jnp.sum(a * b, -1) / jnp.maximum(na * nb, eps)


def simsiam_loss(p1: ArrayLike, p2: ArrayLike, z1: ArrayLike, z2: ArrayLike) -> jax.Array:
    """`-1/2 [cos(p1, sg(z2)) + cos(p2, sg(z1))]`, averaged over the batch `[B, D]`; in [-1, 1]."""
    p1, p2, z1, z2 = (jnp.asarray(a) for a in (p1, p2, z1, z2))
    if not (p1.shape == p2.shape == z1.shape == z2.shape):
        raise ValueError(f"simsiam_loss: p1, p2, z1, z2 must have one shape, got "
                         f"{[tuple(a.shape) for a in (p1, p2, z1, z2)]}")
    sg = jax.lax.stop_gradient
    return -0.5 * (jnp.mean(_cos(p1, sg(z2))) + jnp.mean(_cos(p2, sg(z1))))
