"""Which way the head faces (`refine`'s front-back evidence): a crop around it and a small net.

Letters: H x W the depth frame, K = 14 keypoints (SLP's LSP order), P the crop's side, C = 5
input channels, J joints.

- `head_crop(rgbd, keypoints, size) -> [P, P, C]`: a square around the head, from the thorax
  keypoint (the neck) to the head top and as much again around, turned so that the head top
  is up (row 0) and sampled at the nearest pixels: the RGB (minus 0.5), the depth about the
  crop's median of valid pixels (x `DEPTH_SCALE`, metres; 0 where missing), its validity.
- `head_facing(transforms, normal)`: the cosine between the head joint's forward axis (the
  face's, SMPL's rest +z) and a plane's normal: 1 the face up, -1 the face down (the label
  the head learns, and what `refine` compares each fitted start with).
- `FacingHead`: a trained `models.FacingNet` (its width and crop size) and its parameters, a
  pytree; `facing_of(head, crops) -> [...]` its estimate; `load_facing_head(name_or_path)` reads
  one (the shipped `facing-small`, in `patient_jax/pretrained/`), `save_facing_head(path, head,
  meta)` writes one (`infer.surfaces`' npz format: the arrays and a JSON meta entry, no pickle).
"""

from __future__ import annotations

from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

import smpl
from patient_jax.infer.surfaces import SURFACE_HEADS, load_head_arrays, save_head_arrays
from patient_jax.models.facing import FacingNet

__all__ = ["FacingHead", "head_crop", "head_facing", "facing_of", "load_facing_head", "save_facing_head",
           "FACING_CHANNELS", "DEPTH_SCALE", "NECK", "HEAD_TOP"]

FACING_CHANNELS = 5
DEPTH_SCALE = 10.0  # the depth channel is metres x this
NECK, HEAD_TOP = 12, 13  # SLP's "Thorax" and "Head top" (LSP order)
CROP_SCALE = 2.0  # the crop's side in neck-to-head-top lengths
MIN_SIDE = 8.0  # px
HEAD_JOINT = smpl.SMPL_JOINT_NAMES.index("Head")


def head_crop(rgbd: ArrayLike, keypoints: ArrayLike, size: int = 32) -> jax.Array:
    """`rgbd [H, W, 4]` (RGB in [0, 1], depth metres, 0 = missing), `keypoints [K, 2]` (px of
    that frame) -> `[P, P, C]` (module docstring); outside the frame every channel is 0."""
    x = jnp.asarray(rgbd, jnp.float32)
    kp = jnp.asarray(keypoints, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != 4:
        raise ValueError(f"head_crop: rgbd must be [H, W, 4] (RGB and depth), got shape {tuple(x.shape)}")
    if kp.ndim != 2 or kp.shape[0] <= HEAD_TOP or kp.shape[1] != 2:
        raise ValueError(f"head_crop: keypoints must be [K, 2] with K >= {HEAD_TOP + 1} (SLP's order: thorax "
                         f"{NECK}, head top {HEAD_TOP}), got shape {tuple(kp.shape)}")
    if int(size) < 1:
        raise ValueError(f"head_crop: size must be a positive number of pixels, got {size}")
    H, W = x.shape[:2]
    neck, top = kp[NECK], kp[HEAD_TOP]
    up = top - neck
    length = jnp.linalg.norm(up)
    up = jnp.where(length > 1e-3, up / jnp.maximum(length, 1e-3), jnp.array([0.0, -1.0]))
    right = jnp.array([-up[1], up[0]])  # image x right when the head top is up (y down)
    side = jnp.maximum(CROP_SCALE * length, MIN_SIDE)
    centre = 0.5 * (neck + top)
    g = (jnp.arange(size, dtype=jnp.float32) + 0.5) / size - 0.5
    rows, cols = jnp.meshgrid(g, g, indexing="ij")
    pts = centre + side * (cols[..., None] * right - rows[..., None] * up)  # [P, P, 2] (x, y)
    ix, iy = jnp.round(pts[..., 0]).astype(jnp.int32), jnp.round(pts[..., 1]).astype(jnp.int32)
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    px = x[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)]
    d = px[..., 3]
    valid = inside & (d > 0)
    med = jnp.nanmedian(jnp.where(valid, d, jnp.nan))
    med = jnp.where(jnp.isfinite(med), med, 0.0)
    rel = jnp.where(valid, DEPTH_SCALE * (d - med), 0.0)
    rgb = jnp.where(inside[..., None], px[..., :3] - 0.5, 0.0)
    return jnp.concatenate([rgb, rel[..., None], valid[..., None].astype(jnp.float32)], -1)


def head_facing(transforms: ArrayLike, normal: ArrayLike) -> jax.Array:
    """`transforms [..., J, 4, 4]` (`smpl.forward`'s world transforms), `normal [..., 3]` (the
    table's, up, in the same frame) -> `[...]` the cosine between the head's forward axis and
    the normal."""
    T = jnp.asarray(transforms)
    fwd = T[..., HEAD_JOINT, :3, 2]
    n = jnp.asarray(normal, T.dtype)
    return jnp.sum(fwd * n, -1) / jnp.maximum(jnp.linalg.norm(fwd, axis=-1) * jnp.linalg.norm(n, axis=-1), 1e-9)


class FacingHead(flax.struct.PyTreeNode):
    """A trained facing estimator: `params` (a pytree) and its static `width`, crop `size`."""

    params: dict
    width: int = flax.struct.field(pytree_node=False, default=16)
    size: int = flax.struct.field(pytree_node=False, default=32)

    @property
    def module(self) -> FacingNet:
        return FacingNet(width=self.width)


def facing_of(head: FacingHead, crops: ArrayLike) -> jax.Array:
    """`crops [..., P, P, C]` (`head_crop`'s at the head's `size`) -> the estimated facing `[...]`
    in (-1, 1)."""
    x = jnp.asarray(crops, jnp.float32)
    want = (head.size, head.size, FACING_CHANNELS)
    if x.ndim < 3 or tuple(x.shape[-3:]) != want:
        raise ValueError(f"facing_of: crops must be [..., {want[0]}, {want[1]}, {want[2]}] (head_crop at this "
                         f"head's size {head.size}), got shape {tuple(x.shape)}")
    lead = x.shape[:-3]
    out, _ = head.module.apply({"params": head.params}, x.reshape((-1,) + x.shape[-3:]))
    return out.reshape(lead)


def save_facing_head(path, head: FacingHead, meta: dict | None = None) -> Path:
    """Write `head` as an npz (`params/...` and a JSON `meta`: kind, width, size, channels, `meta`'s entries)."""
    return save_head_arrays(path, head.params, {"kind": "facing_head", "width": head.width, "size": head.size,
                                                 "channels": FACING_CHANNELS, **(meta or {})})


_HEADS: dict = {}


def _template(width: int):
    return jax.eval_shape(lambda: FacingNet(width=width).init(jax.random.PRNGKey(0),
                                                              jnp.zeros((1, 16, 16, FACING_CHANNELS))))


def load_facing_head(name_or_path="facing-small") -> FacingHead:
    """A `save_facing_head` file, by path or by the name of a shipped one (`patient_jax/pretrained/`).
    Every array is checked against the network its meta names; a corrupt file is a ValueError."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = SURFACE_HEADS / f"{name_or_path}.npz"
    if not p.is_file():
        raise FileNotFoundError(f"facing head not found: {name_or_path} (a save_facing_head .npz, or a shipped name "
                                f"in {SURFACE_HEADS}: {sorted(q.stem for q in SURFACE_HEADS.glob('facing-*.npz'))})")
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _HEADS:
        def check(meta):
            width, size = int(meta["width"]), int(meta["size"])
            if meta.get("kind") != "facing_head" or meta.get("channels") != FACING_CHANNELS or size < 8 or width < 1:
                raise ValueError(f"{p}: not a facing head of {FACING_CHANNELS} input channels (meta {meta})")
            return _template(width), f"FacingNet(width={width})"

        params, meta = load_head_arrays(p, check, "facing head")
        _HEADS[key] = FacingHead(params=params, width=int(meta["width"]), size=int(meta["size"]))
    return _HEADS[key]
