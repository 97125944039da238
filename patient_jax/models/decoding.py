"""Heatmap decoding, batched and jittable.

Letters: B batch (any number of leading dims), H/W heatmap height/width,
K joints. Coordinates are `(x, y)` in heatmap pixels with pixel centres at
integers (pixel (0, 0) covers [-0.5, 0.5)^2), the convention of
`data_synth.pairs` and `patient_jax.datasets`.

- `method="argmax"`: the peak, moved a quarter pixel toward the higher
  neighbour along x and y (HRNet / SimpleBaseline).
- `method="dark"`: DARK (Zhang et al., CVPR 2020). The heatmap is smoothed
  by a Gaussian of `blur_sigma` px (its "distribution modulation"), and a
  second-order Taylor expansion of its log at the peak gives the offset
  `-H^-1 g` (central differences). Where the Hessian is not negative
  definite, the offset leaves the pixel's neighbourhood (|offset| > 1) or
  the peak is on the border, the quarter-pixel result is kept.

`confidence` is the heatmap's maximum. `peak_mass` is `predict`'s keypoint confidence: the
heatmap's share of its mass in the 3 x 3 px around its peak.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = ["decode_heatmaps", "heatmap_to_image", "gaussian_blur", "decode_to_frame", "decode_keypoints",
           "peak_mass"]


def _blur_matrix(n: int, sigma: float, dtype) -> jax.Array:
    i = jnp.arange(n, dtype=dtype)
    g = jnp.exp(-0.5 * ((i[:, None] - i[None, :]) / sigma) ** 2)
    return g


def gaussian_blur(heatmaps: ArrayLike, sigma: float) -> jax.Array:
    """`[..., H, W, K]` blurred by a Gaussian of `sigma` px (zero outside), peak values kept."""
    h = jnp.asarray(heatmaps)
    H, W = h.shape[-3], h.shape[-2]
    gy, gx = _blur_matrix(H, sigma, h.dtype), _blur_matrix(W, sigma, h.dtype)
    b = jnp.einsum("yh,...hwk,xw->...yxk", gy, h, gx)
    peak_in = jnp.max(h, axis=(-3, -2), keepdims=True)
    peak_out = jnp.max(b, axis=(-3, -2), keepdims=True)
    return b * peak_in / jnp.where(peak_out > 0, peak_out, 1.0)


def _take(h, y, x):
    """h [N, H, W] at integer y, x [N] (clamped to the grid)."""
    H, W = h.shape[1:]
    y = jnp.clip(y, 0, H - 1)
    x = jnp.clip(x, 0, W - 1)
    return h[jnp.arange(h.shape[0]), y, x]


def decode_heatmaps(heatmaps: ArrayLike, method: str = "dark", blur_sigma: float = 2.0) -> tuple[jax.Array, jax.Array]:
    """`heatmaps [..., H, W, K]` -> `(coords [..., K, 2] (x, y) heatmap px, confidence [..., K])`."""
    h = jnp.asarray(heatmaps)
    if h.ndim < 3:
        raise ValueError(f"decode_heatmaps: expected heatmaps [..., H, W, K], got shape {tuple(h.shape)}")
    if method not in ("dark", "argmax"):
        raise ValueError(f"decode_heatmaps: method must be 'dark' or 'argmax', got {method!r}")
    if not jnp.issubdtype(h.dtype, jnp.floating):
        h = h.astype(jnp.float32)
    h = h.astype(jnp.promote_types(h.dtype, jnp.float32))
    lead, (H, W, K) = h.shape[:-3], h.shape[-3:]
    flat = jnp.moveaxis(h.reshape((-1, H, W, K)), -1, 1).reshape(-1, H, W)  # [N, H, W]
    idx = jnp.argmax(flat.reshape(flat.shape[0], -1), axis=-1)
    py, px = idx // W, idx % W
    conf = _take(flat, py, px)
    # quarter-pixel shift toward the higher neighbour (not on the border)
    dx = _take(flat, py, px + 1) - _take(flat, py, px - 1)
    dy = _take(flat, py + 1, px) - _take(flat, py - 1, px)
    inner_x = (px > 0) & (px < W - 1)
    inner_y = (py > 0) & (py < H - 1)
    qx = px + jnp.where(inner_x, 0.25 * jnp.sign(dx), 0.0)
    qy = py + jnp.where(inner_y, 0.25 * jnp.sign(dy), 0.0)
    coords = jnp.stack([qx, qy], -1).astype(h.dtype)
    if method == "dark":
        blurred = gaussian_blur(flat[..., None], blur_sigma)[..., 0] if blur_sigma > 0 else flat
        L = jnp.log(jnp.maximum(blurred, 1e-10))
        at = lambda oy, ox: _take(L, py + oy, px + ox)  # noqa: E731
        c = at(0, 0)
        gx = 0.5 * (at(0, 1) - at(0, -1))
        gy = 0.5 * (at(1, 0) - at(-1, 0))
        hxx = at(0, 1) - 2 * c + at(0, -1)
        hyy = at(1, 0) - 2 * c + at(-1, 0)
        hxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
        det = hxx * hyy - hxy * hxy
        ok = (det > 0) & (hxx < 0) & inner_x & inner_y
        safe = jnp.where(ok, det, 1.0)
        ox = -(hyy * gx - hxy * gy) / safe
        oy = -(-hxy * gx + hxx * gy) / safe
        ok = ok & (jnp.abs(ox) <= 1.0) & (jnp.abs(oy) <= 1.0)
        dark = jnp.stack([px + ox, py + oy], -1).astype(h.dtype)
        coords = jnp.where(ok[:, None], dark, coords)
    coords = coords.reshape(lead + (K, 2))
    return coords, conf.reshape(lead + (K,))


def heatmap_to_image(coords: ArrayLike, box: ArrayLike, heatmap_size: int | tuple[int, int]) -> jax.Array:
    """Heatmap px `[..., K, 2]` -> image px, through the square crop `box [..., 3] = (x0, y0, side)`
    of `patient_jax.datasets` and `data_synth.pairs` (pixel centres at integers: the box edge
    `x0` is the heatmap edge -0.5; `side` image px map onto the heatmap), so
    `image = (coords + 0.5) * side / heatmap_size + (x0, y0)`."""
    coords, box = jnp.asarray(coords), jnp.asarray(box)
    if coords.shape[-1:] != (2,) or box.shape[-1:] != (3,):
        raise ValueError(f"heatmap_to_image: expected coords [..., K, 2] and box [..., 3], got "
                         f"{tuple(coords.shape)} and {tuple(box.shape)}")
    hw = (heatmap_size, heatmap_size) if isinstance(heatmap_size, int) else tuple(heatmap_size)
    scale = box[..., None, 2:3] / jnp.asarray([hw[1], hw[0]], coords.dtype)
    return (coords + 0.5) * scale + box[..., None, :2]


@jax.jit
def decode_to_frame(heatmaps: ArrayLike, box: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """`heatmaps [N, h, h, K]`, crop boxes `box [N, 3]` -> keypoints `[N, K, 2]` (image px, DARK),
    confidence `[N, K]`."""
    xy, conf = decode_heatmaps(heatmaps, "dark")
    return heatmap_to_image(xy, box, heatmaps.shape[1]), conf


def decode_keypoints(heatmaps: np.ndarray, box: np.ndarray, batch: int = 256) -> np.ndarray:
    """`decode_to_frame` over `heatmaps [N, h, h, K]` in chunks of `batch`: keypoints `[N, K, 2]`."""
    out = [decode_to_frame(jnp.asarray(heatmaps[i:i + batch]), jnp.asarray(box[i:i + batch]))[0]
           for i in range(0, len(heatmaps), batch)]
    return np.concatenate([np.asarray(o) for o in out])


@jax.jit
def peak_mass(heatmaps: ArrayLike) -> jax.Array:
    """`[..., H, W, K]` -> `[..., K]` in [0, 1]: each heatmap's largest share of its total mass
    in a 3 x 3 px window (zero outside the map), `predict`'s keypoint confidence (the
    regressor's input amplitudes are drawn from it). An all-zero heatmap scores 0."""
    h = jnp.asarray(heatmaps)
    if h.ndim < 3:
        raise ValueError(f"peak_mass: expected heatmaps [..., H, W, K], got shape {tuple(h.shape)}")
    lead = h.shape[:-3]
    h = h.reshape((-1,) + h.shape[-3:])
    p = h / jnp.maximum(jnp.sum(h, axis=(1, 2), keepdims=True), 1e-9)
    win = jax.lax.reduce_window(p, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), "SAME")
    return jnp.max(win, axis=(1, 2)).reshape(lead + h.shape[-1:])
