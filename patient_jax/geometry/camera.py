"""Camera frames and the crops' pixel convention.

Letters: K keypoints, H x W an image, C channels, S a crop's side in px.

Pixel convention everywhere: pixel centres at integers; a crop box `(x0, y0, side)` in
image px has its edge at `x0` (image px `x0` maps to crop px `-0.5`) and `side` image px
map onto the `S` crop px: crop px `p = (x - x0) * S / side - 0.5` (`box_affine`);
`models.heatmap_to_image` inverts it.

- `box_affine(box, S)`: that map as a `[2, 3]` affine (for OpenCV's `warpAffine`).
- `to_crop(xy, box, S)`: image px -> crop px; `crop_K(K, box, S)`: a crop's intrinsics.
- `keypoint_box(keypoints, padding)`: the square box around keypoints (the training crops').
- `crop_frames(image, box, S, order)`: the crop itself, in JAX.
- `input_to_heatmap(xy, S, h)`: crop (input) px -> heatmap px.
- `apply_homography(H, xy)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = ["box_affine", "to_crop", "crop_K", "keypoint_box", "crop_frames", "input_to_heatmap", "apply_homography"]


def box_affine(box: ArrayLike, size: int) -> np.ndarray:
    """`box (x0, y0, side)` -> `[2, 3]`: image px -> crop px, `p = (x - x0) * size / side - 0.5`."""
    x0, y0, side = (float(v) for v in np.asarray(box, np.float64))
    s = size / side
    return np.array([[s, 0, -x0 * s - 0.5], [0, s, -y0 * s - 0.5]])


def to_crop(xy: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """Image px `[N, K, 2]` -> crop px of boxes `[N, 3]` resized to `size`."""
    return (xy - box[:, None, :2]) * (size / box[:, None, 2:3]) - 0.5


def crop_K(K: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """The intrinsics `K [3, 3]` of a crop of `box = (x0, y0, side)` resized to `size` px."""
    return np.concatenate([box_affine(box, size), [[0.0, 0.0, 1.0]]]) @ K


def keypoint_box(keypoints: jax.Array, padding: float) -> jax.Array:
    """`[..., K, 2]` -> the crops' box `[..., 3]` = (x0, y0, side): `padding` x the longest side
    of the keypoints' box, centred (`data.readers.crop_example`)."""
    lo, hi = keypoints.min(-2), keypoints.max(-2)
    side = jnp.maximum(padding * jnp.max(hi - lo, -1), 16.0)
    c = (lo + hi) / 2
    return jnp.concatenate([c - side[..., None] / 2, side[..., None]], -1)


def crop_frames(image: ArrayLike, box: ArrayLike, size: int, order: int) -> jax.Array:
    """`image [H, W, C]`, `box [3]` -> `[size, size, C]`: the crops' convention (crop px
    `p = (x - x0) * size / side - 0.5`), `order` 1 bilinear or 0 nearest, 0 outside."""
    img = jnp.asarray(image)
    box = jnp.asarray(box, jnp.float32)
    p = jnp.arange(size, dtype=jnp.float32)
    s = box[2] / size
    xs = (p + 0.5) * s + box[0]
    ys = (p + 0.5) * s + box[1]
    Y, X = jnp.meshgrid(ys, xs, indexing="ij")
    chans = [jax.scipy.ndimage.map_coordinates(img[..., c], [Y, X], order=order, mode="constant", cval=0.0)
             for c in range(img.shape[-1])]
    return jnp.stack(chans, -1)


def input_to_heatmap(xy, input_size: int, heatmap_size: int):
    """Crop (input) px -> heatmap px (both with pixel centres at integers)."""
    r = heatmap_size / input_size
    return (xy + 0.5) * r - 0.5


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """`xy [..., 2]` -> `[..., 2]` through the 3 x 3 homography H."""
    p = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1) @ np.asarray(H, np.float64).T
    return p[..., :2] / p[..., 2:]
