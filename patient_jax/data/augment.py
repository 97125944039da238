"""Augmentations, pure JAX (jit/vmap), one key per example.

Letters: S crop (input) size, K = 14 joints, H x W a depth image.

- `augment_keypoints(key, ex, cfg)`: a keypoint crop's jitter (shift and scale drawn like the
  patient finder's box errors, from a crop cached with context around it), rotation, scale,
  flip with the left/right swap, colour jitter for RGB and, for depth, offset, scale, noise,
  holes and dropout patches (`AugConfig`).
- `augment_depth(key, depth, cfg)`, `augment_depth_batch`: SimSiam's depth views (resized
  crop, flip, scale/offset, noise, blur, erasing, holes) on metres with 0 = missing, `[H, W]`
  or `[H, W, 1]` (`DepthAugConfig`).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from data_synth.pairs import FLIP_PAIRS
from data_synth.rng import Draws

__all__ = ["AugConfig", "augment_keypoints", "out_size", "FLIP_PERM", "DepthAugConfig", "augment_depth", "augment_depth_batch"]

FLIP_PERM = np.arange(14)
for _a, _b in FLIP_PAIRS:
    FLIP_PERM[_a], FLIP_PERM[_b] = _b, _a


@dataclasses.dataclass(frozen=True)
class AugConfig:
    """A keypoint crop's augmentation. The input crop may be cached with context: its side is
    `context` x the nominal crop's (same centre), and the output is `out_size` px (None: the
    input's size over `context`). The crop's jitter, in units of the nominal side: centre shift
    ~ N(shift_mean, shift_std) per axis, log side ~ N(log_scale_mean, log_scale_std), each cut
    at `jitter_clip` sigmas (`train.tasks.keypoints` reads them from the finder's measured
    errors). Depth (1 channel: metres, 0 missing; 2 channels: height above the table and
    validity): offset, scale, Gaussian noise, holes and dropout patches."""

    rotation: float = 30.0  # degrees, uniform +-
    rotation_prob: float = 0.6
    scale: float = 0.25  # zoom factor in [1 - s, 1 + s]
    flip_prob: float = 0.5
    brightness: float = 0.3  # RGB only: factors in [1 - x, 1 + x]
    contrast: float = 0.3
    saturation: float = 0.3
    enabled: bool = True
    # the crop's jitter (units of the nominal crop's side)
    context: float = 1.0
    out_size: int | None = None
    shift_mean: tuple = (0.0, 0.0)
    shift_std: tuple = (0.0, 0.0)
    log_scale_mean: float = 0.0
    log_scale_std: float = 0.0
    jitter_clip: float = 2.5
    # depth
    depth_offset: float = 0.0  # metres, uniform +-
    depth_scale: float = 0.0  # factor in [1 - x, 1 + x]
    depth_noise: float = 0.0  # metres: sigma ~ U(0, x)
    hole_fraction: float = 0.0  # pixels dropped ~ U(0, x)
    patch_prob: float = 0.0  # each of `patches` rectangles dropped with this probability
    patches: int = 3
    patch_size: tuple = (0.05, 0.25)  # a patch's side, fraction of the crop's

    def __post_init__(self):
        for name in ("rotation_prob", "flip_prob", "patch_prob", "hole_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"AugConfig: {name} must be in [0, 1], got {getattr(self, name)}")
        if self.context < 1:
            raise ValueError(f"AugConfig: context must be >= 1 (the cached crop around the nominal one), got "
                             f"{self.context}")
        if min(self.shift_std) < 0 or self.log_scale_std < 0 or self.jitter_clip <= 0:
            raise ValueError("AugConfig: shift_std and log_scale_std must be >= 0 and jitter_clip > 0")
        if not 0 < self.patch_size[0] <= self.patch_size[1] <= 1:
            raise ValueError(f"AugConfig: patch_size must be 0 < lo <= hi <= 1, got {self.patch_size}")


def _warp(img, m_inv, order, size=None):
    """img [Si, Si, C] sampled at m_inv @ (x, y, 1) for every output pixel of a `size` x `size`
    output (default Si; zeros outside)."""
    S = img.shape[0] if size is None else size
    g = jnp.arange(S, dtype=jnp.float32)
    yy, xx = jnp.meshgrid(g, g, indexing="ij")
    sx = m_inv[0, 0] * xx + m_inv[0, 1] * yy + m_inv[0, 2]
    sy = m_inv[1, 0] * xx + m_inv[1, 1] * yy + m_inv[1, 2]
    f = partial(jax.scipy.ndimage.map_coordinates, coordinates=[sy, sx], order=order, mode="constant", cval=0.0)
    return jnp.stack([f(img[..., c]) for c in range(img.shape[-1])], -1)


def out_size(cfg: AugConfig, size: int) -> int:
    """The output side of `augment_keypoints` for an input crop of `size` px."""
    return int(cfg.out_size) if cfg.out_size else int(round(size / cfg.context))


def _jitter(d: Draws, cfg: AugConfig):
    """The crop's centre shift [2] and side factor (3 draws)."""
    z = jnp.clip(d.normal((3,)), -cfg.jitter_clip, cfg.jitter_clip)
    shift = jnp.asarray(cfg.shift_mean) + jnp.asarray(cfg.shift_std) * z[:2]
    return shift, jnp.exp(cfg.log_scale_mean + cfg.log_scale_std * z[2])


def _depth_values(d: Draws, img, cfg: AugConfig):
    """Offset, scale, noise, holes and dropout patches of a depth crop `[S, S, 1]` (metres, 0 =
    missing) or `[S, S, 2]` (height, validity); `4 + 2 S^2 + 5 patches` draws."""
    S = img.shape[0]
    if img.shape[-1] == 2:
        val, valid = img[..., 0], img[..., 1] > 0.5
    else:
        val, valid = img[..., 0], img[..., 0] > 0
    val = val * d.uniform((), 1 - cfg.depth_scale, 1 + cfg.depth_scale) + d.uniform((), -cfg.depth_offset,
                                                                                 cfg.depth_offset)
    val = val + d.uniform((), 0.0, cfg.depth_noise) * d.normal((S, S))
    valid &= d.take((S, S)) >= d.uniform((), 0.0, cfg.hole_fraction)
    g = jnp.arange(S, dtype=jnp.float32)
    yy, xx = jnp.meshgrid(g, g, indexing="ij")
    for _ in range(cfg.patches):
        on = d.bernoulli(cfg.patch_prob)
        side = d.uniform((2,), cfg.patch_size[0] * S, cfg.patch_size[1] * S)
        c = d.take((2,)) * S
        inside = (jnp.abs(xx - c[0]) < side[0] / 2) & (jnp.abs(yy - c[1]) < side[1] / 2)
        valid &= ~(on & inside)
    if img.shape[-1] == 2:
        return jnp.stack([jnp.where(valid, val, 0.0), valid.astype(jnp.float32)], -1)
    return jnp.where(valid & (val > 0), val, 0.0)[..., None]


def augment_keypoints(key: jax.Array, ex: dict, cfg: AugConfig) -> dict:
    """One cached crop `{"image" [Si, Si, C] (with `cfg.context` around the nominal crop),
    "joints" [K, 2] (its px), "visible" [K]}` -> augmented, `[S, S, C]` (`out_size`). RGB
    (C = 3, values in [0, 1]) is resampled bilinearly and colour-jittered; depth (C = 1 metres,
    or C = 2 height and validity) by nearest neighbour, so missing pixels stay missing.

    The forward map (input crop px -> output px): the jittered crop (centre shifted, side
    scaled) onto the output, then a flip `x' = S - 1 - x` and a rotation and zoom about the
    output's centre `(S - 1) / 2`."""
    img, xy, vis = ex["image"], ex["joints"], ex["visible"]
    Si = img.shape[0]
    S = out_size(cfg, Si)
    if not cfg.enabled:
        if Si == S:
            return ex
        cfg = dataclasses.replace(cfg, rotation_prob=0.0, scale=0.0, flip_prob=0.0, shift_std=(0.0, 0.0),
                                  log_scale_std=0.0, brightness=0.0, contrast=0.0, saturation=0.0,
                                  depth_offset=0.0, depth_scale=0.0, depth_noise=0.0, hole_fraction=0.0,
                                  patch_prob=0.0)
    depth = img.shape[-1] != 3
    n_depth = (4 + 2 * S * S + 5 * cfg.patches) if depth else 0
    d = Draws(key, 10 + n_depth)  # one threefry call for every draw (data_synth.rng)
    ang = jnp.where(d.bernoulli(cfg.rotation_prob), d.uniform((), -cfg.rotation, cfg.rotation), 0.0) * jnp.pi / 180
    sc = d.uniform((), 1 - cfg.scale, 1 + cfg.scale)
    flip = d.bernoulli(cfg.flip_prob)
    shift, grow = _jitter(d, cfg)
    ci, c = (Si - 1) / 2.0, (S - 1) / 2.0
    side_i = Si / cfg.context  # the nominal crop's side in input px
    k = S / (side_i * grow)  # input px -> output px
    J = jnp.array([[k, 0.0, c - k * (ci + shift[0] * side_i)], [0.0, k, c - k * (ci + shift[1] * side_i)],
                   [0.0, 0.0, 1.0]])
    ca, sa = jnp.cos(ang) * sc, jnp.sin(ang) * sc
    # flip, then rotate and scale about the output's centre
    fx = jnp.where(flip, -1.0, 1.0)
    A = jnp.array([[ca * fx, -sa, 0.0], [sa * fx, ca, 0.0], [0.0, 0.0, 1.0]])
    T = jnp.array([[1.0, 0, c], [0, 1.0, c], [0, 0, 1.0]]) @ A @ jnp.array([[1.0, 0, -c], [0, 1.0, -c], [0, 0, 1.0]])
    T = T @ J
    m_inv = jnp.linalg.inv(T)
    order = 0 if depth else 1
    out = _warp(img.astype(jnp.float32), m_inv, order, S)
    xy2 = xy @ T[:2, :2].T + T[:2, 2]
    perm = jnp.asarray(FLIP_PERM)
    xy2 = jnp.where(flip, xy2[perm], xy2)
    vis2 = jnp.where(flip, vis[perm], vis)
    if depth:
        out = _depth_values(d, out, cfg)
    if img.shape[-1] == 3:
        b = d.uniform((), 1 - cfg.brightness, 1 + cfg.brightness)
        ct = d.uniform((), 1 - cfg.contrast, 1 + cfg.contrast)
        st = d.uniform((), 1 - cfg.saturation, 1 + cfg.saturation)
        grey = jnp.mean(out, -1, keepdims=True)
        out = grey + (out - grey) * st
        out = (out - out.mean()) * ct + out.mean()
        out = jnp.clip(out * b, 0.0, 1.0)
    return {**ex, "image": out, "joints": xy2, "visible": vis2}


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
