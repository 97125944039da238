"""SimSiam (Chen & He, CVPR 2021) on any backbone, and depth-image augmentations.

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

Depth augmentations (`DepthAugConfig`, `augment_depth`, `augment_depth_batch`)
work on depth in metres with 0 = missing, `[H, W]` or `[H, W, 1]`, per example
with its own key, pure JAX (jit/vmap).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from data_synth.rng import Draws
from patient_jax.models.layers import batch_norm, BatchNorm

__all__ = ["SimSiam", "simsiam_loss", "DepthAugConfig", "augment_depth", "augment_depth_batch"]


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


@dataclasses.dataclass(frozen=True)
class DepthAugConfig:
    """Per-example depth augmentations (metres; 0 = missing pixel). Probabilities in [0, 1]."""

    out_size: tuple[int, int] | None = None  # (H, W) of the output; None: the input's
    crop_scale: tuple[float, float] = (0.2, 1.0)  # area fraction of the random resized crop
    crop_ratio: tuple[float, float] = (3 / 4, 4 / 3)  # aspect ratio (w / h)
    flip_prob: float = 0.5
    scale_range: tuple[float, float] = (0.9, 1.1)  # depth *= U(lo, hi)
    offset_range: tuple[float, float] = (-0.1, 0.1)  # depth += U(lo, hi) metres
    noise_prob: float = 0.8
    noise_std: float = 0.01  # metres
    blur_prob: float = 0.5
    blur_sigma: tuple[float, float] = (0.1, 2.0)  # px
    erase_prob: float = 0.5
    erase_area: tuple[float, float] = (0.02, 0.2)  # fraction of the image set missing
    hole_prob: float = 0.5
    hole_fraction: tuple[float, float] = (0.0, 0.05)  # fraction of pixels dropped

    def __post_init__(self):
        for name in ("flip_prob", "noise_prob", "blur_prob", "erase_prob", "hole_prob"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"DepthAugConfig: {name} must be in [0, 1], got {v}")
        for name in ("crop_scale", "crop_ratio", "scale_range", "offset_range", "blur_sigma", "erase_area",
                     "hole_fraction"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"DepthAugConfig: {name} must be (lo, hi) with lo <= hi, got {(lo, hi)}")
        if not 0 < self.crop_scale[0] <= self.crop_scale[1] <= 1:
            raise ValueError(f"DepthAugConfig: crop_scale must be within (0, 1], got {self.crop_scale}")


def _masked_blur(d, valid, sigma, radius=6):
    t = jnp.arange(-radius, radius + 1, dtype=d.dtype)
    k = jnp.exp(-0.5 * (t / sigma) ** 2)
    k = k / jnp.sum(k)

    def sep(a):
        a = jax.vmap(lambda r: jnp.convolve(r, k, mode="same"))(a)
        return jax.vmap(lambda c: jnp.convolve(c, k, mode="same"), in_axes=1, out_axes=1)(a)

    num, den = sep(d * valid), sep(valid)
    return jnp.where(den > 1e-3, num / jnp.where(den > 1e-3, den, 1.0), 0.0)


def augment_depth(key: jax.Array, depth: ArrayLike, cfg: DepthAugConfig = DepthAugConfig()) -> jax.Array:
    """One augmented view of `depth [H, W]` or `[H, W, 1]` -> `[Ho, Wo, 1]` (metres, 0 = missing)."""
    d = jnp.asarray(depth, jnp.float32)
    if d.ndim == 3:
        if d.shape[-1] != 1:
            raise ValueError(f"augment_depth: expected depth [H, W] or [H, W, 1], got {tuple(d.shape)}")
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"augment_depth: expected depth [H, W] or [H, W, 1], got {tuple(d.shape)}")
    H, W = d.shape
    Ho, Wo = cfg.out_size or (H, W)
    # every draw from one threefry call (each jax.random call is a kernel of its own to compile)
    dr = Draws(key, 17 + 2 * Ho * Wo)
    u = lambda lo_hi, shape=(): dr.uniform(shape, lo_hi[0], lo_hi[1])  # noqa: E731
    # random resized crop (box in input px, then bilinear resampling of valid pixels)
    area = u(cfg.crop_scale) * H * W
    log_r = u((jnp.log(cfg.crop_ratio[0]), jnp.log(cfg.crop_ratio[1])))
    r = jnp.exp(log_r)
    cw = jnp.clip(jnp.sqrt(area * r), 1.0, W)
    ch = jnp.clip(jnp.sqrt(area / r), 1.0, H)
    x0 = dr.take() * (W - cw)
    y0 = dr.take() * (H - ch)
    ys = y0 + (jnp.arange(Ho) + 0.5) * ch / Ho - 0.5
    xs = x0 + (jnp.arange(Wo) + 0.5) * cw / Wo - 0.5
    flip = dr.bernoulli(cfg.flip_prob)
    xs = jnp.where(flip, xs[::-1], xs)
    yy, xx = jnp.meshgrid(ys, xs, indexing="ij")
    valid = (d > 0).astype(jnp.float32)
    sample = partial(jax.scipy.ndimage.map_coordinates, coordinates=[yy, xx], order=1, mode="nearest")
    num, den = sample(d * valid), sample(valid)
    out_valid = den > 0.5
    out = jnp.where(out_valid, num / jnp.where(out_valid, den, 1.0), 0.0)
    v = out_valid.astype(jnp.float32)
    # depth scale and offset, noise (valid pixels only)
    out = out * u(cfg.scale_range) + u(cfg.offset_range)
    noisy = dr.bernoulli(cfg.noise_prob)
    out = out + jnp.where(noisy, cfg.noise_std, 0.0) * dr.normal(out.shape)
    # blur
    sigma = u(cfg.blur_sigma)
    out = jnp.where(dr.bernoulli(cfg.blur_prob), _masked_blur(out, v, sigma), out)
    # random erasing: one rectangle set missing
    ea = u(cfg.erase_area) * Ho * Wo
    er = jnp.exp(u((jnp.log(0.3), jnp.log(3.3))))
    ew, eh = jnp.minimum(jnp.sqrt(ea * er), Wo), jnp.minimum(jnp.sqrt(ea / er), Ho)
    e0 = dr.take((2,)) * jnp.array([Wo - ew, Ho - eh])
    gy, gx = jnp.meshgrid(jnp.arange(Ho), jnp.arange(Wo), indexing="ij")
    in_rect = (gx >= e0[0]) & (gx < e0[0] + ew) & (gy >= e0[1]) & (gy < e0[1] + eh)
    erase = dr.bernoulli(cfg.erase_prob) & in_rect
    # missing-pixel holes
    frac = jnp.where(dr.bernoulli(cfg.hole_prob), u(cfg.hole_fraction), 0.0)
    holes = dr.take((Ho, Wo)) < frac
    assert dr.used == 17 + 2 * Ho * Wo
    keep = out_valid & ~erase & ~holes & (out > 0)
    return jnp.where(keep, out, 0.0)[..., None]


@partial(jax.jit, static_argnums=(2,))
def augment_depth_batch(key: jax.Array, depth: ArrayLike, cfg: DepthAugConfig = DepthAugConfig()) -> jax.Array:
    """`depth [B, H, W(, 1)]` -> `[B, Ho, Wo, 1]`, one key per example (`split(key, B)`)."""
    depth = jnp.asarray(depth)
    if depth.ndim not in (3, 4):
        raise ValueError(f"augment_depth_batch: expected depth [B, H, W] or [B, H, W, 1], got {tuple(depth.shape)}")
    keys = jax.random.split(key, depth.shape[0])
    return jax.vmap(augment_depth, in_axes=(0, 0, None))(keys, depth, cfg)
