"""Training inputs: cached SLP crops, jitted augmentation, network input normalisation,
and the deterministic data sources the training loop reads (`patient_jax.training.DataSource`).

Letters: N examples, B batch, S crop (input) size, h heatmap size (S / 4), K = 14 joints,
H x W depth frame.

Pixel convention everywhere: pixel centres at integers; a crop box `(x0, y0, side)` in
image px has its edge at `x0` (image px `x0` maps to crop px `-0.5`) and `side` image px
map onto the `S` crop px (see `datasets.crop_example` and `models.heatmap_to_image`).

- `network_rgb(rgb01)`: `[..., 3]` in [0, 1] -> ImageNet-normalised.
- `network_depth(depth_m)`: `[..., H, W, 1]` metres (0 = missing) -> height above the
  crop's median surface in units of 0.25 m (`(median - d) / 0.25`), missing pixels 0.
- `CropCache`: an `SLPDataset` split decoded, warped into the depth frame and cropped once,
  kept in memory and as an `.npz` in the workdir (no pickle).
- `augment_keypoints(key, ex, cfg)`: rotation, scale, flip with the left/right swap, and
  colour jitter for RGB, pure JAX (vmapped by the sources).
- `EpochOrder`: which examples (and which per-example keys) step `t` takes: a seeded
  permutation per epoch, so that any step can be rebuilt from its number (exact resume).
- `KeypointSource`: cached crops in that order, augmented, with Gaussian targets.
  `DepthFrameSource`: two SimSiam views of unlabeled depth frames. `ArraySource`: plain
  in-memory arrays (the fusion classifier's features).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from data_synth.pairs import FLIP_PAIRS, draw_heatmaps
from data_synth.rng import Draws
from patient_jax.datasets import COVERS, SLP_DEPTH_FOCAL, DepthFolder, SLPDataset, crop_example, joint_depths

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "network_rgb", "network_depth", "input_to_heatmap", "AugConfig",
           "augment_keypoints", "CropCache", "EpochOrder", "KeypointSource", "ArraySource", "DepthFrameSource",
           "load_depth_frames", "FLIP_PERM", "missing_data_message"]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
DEPTH_UNIT = 0.25  # metres per unit of the depth network input

FLIP_PERM = np.arange(14)
for _a, _b in FLIP_PAIRS:
    FLIP_PERM[_a], FLIP_PERM[_b] = _b, _a


def missing_data_message(root) -> str:
    return (f"no SLP-layout data at {root}. Render a synthetic tree with\n"
            f"  patient-jax synth-slp --subjects 1-30 --frames 12 --out {root}\n"
            f"  patient-jax synth-slp --subjects 91-102 --frames 6 --out {root}\n"
            f"or put the real SLP dataset there ({root}/danaLab/00001/..., see README), "
            f"or pass --set data_root=PATH")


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


def input_to_heatmap(xy, input_size: int, heatmap_size: int):
    """Crop (input) px -> heatmap px (both with pixel centres at integers)."""
    r = heatmap_size / input_size
    return (xy + 0.5) * r - 0.5


# --------------------------------------------------------------------------- augmentation

@dataclasses.dataclass(frozen=True)
class AugConfig:
    rotation: float = 30.0  # degrees, uniform +-
    rotation_prob: float = 0.6
    scale: float = 0.25  # zoom factor in [1 - s, 1 + s]
    flip_prob: float = 0.5
    brightness: float = 0.3  # RGB only: factors in [1 - x, 1 + x]
    contrast: float = 0.3
    saturation: float = 0.3
    enabled: bool = True


def _warp(img, m_inv, order):
    """img [S, S, C] sampled at m_inv @ (x, y, 1) for every output pixel (zeros outside)."""
    S = img.shape[0]
    g = jnp.arange(S, dtype=jnp.float32)
    yy, xx = jnp.meshgrid(g, g, indexing="ij")
    sx = m_inv[0, 0] * xx + m_inv[0, 1] * yy + m_inv[0, 2]
    sy = m_inv[1, 0] * xx + m_inv[1, 1] * yy + m_inv[1, 2]
    f = partial(jax.scipy.ndimage.map_coordinates, coordinates=[sy, sx], order=order, mode="constant", cval=0.0)
    return jnp.stack([f(img[..., c]) for c in range(img.shape[-1])], -1)


def augment_keypoints(key: jax.Array, ex: dict, cfg: AugConfig) -> dict:
    """One cached crop `{"image" [S, S, C], "joints" [K, 2] (crop px), "visible" [K]}` -> augmented.
    RGB (C = 3, values in [0, 1]) is resampled bilinearly and colour-jittered; depth (C = 1)
    by nearest neighbour, so missing pixels stay missing."""
    img, xy, vis = ex["image"], ex["joints"], ex["visible"]
    if not cfg.enabled:
        return ex
    S = img.shape[0]
    d = Draws(key, 7)  # one threefry call for every draw (data_synth.rng)
    ang = jnp.where(d.bernoulli(cfg.rotation_prob), d.uniform((), -cfg.rotation, cfg.rotation), 0.0) * jnp.pi / 180
    sc = d.uniform((), 1 - cfg.scale, 1 + cfg.scale)
    flip = d.bernoulli(cfg.flip_prob)
    c = (S - 1) / 2.0
    ca, sa = jnp.cos(ang) * sc, jnp.sin(ang) * sc
    # forward map (crop px -> augmented px): flip, then rotate and scale about the centre
    fx = jnp.where(flip, -1.0, 1.0)
    A = jnp.array([[ca * fx, -sa, 0.0], [sa * fx, ca, 0.0], [0.0, 0.0, 1.0]])
    T = jnp.array([[1.0, 0, c], [0, 1.0, c], [0, 0, 1.0]]) @ A @ jnp.array([[1.0, 0, -c], [0, 1.0, -c], [0, 0, 1.0]])
    m_inv = jnp.linalg.inv(T)
    order = 1 if img.shape[-1] == 3 else 0
    out = _warp(img.astype(jnp.float32), m_inv, order)
    xy2 = xy @ T[:2, :2].T + T[:2, 2]
    perm = jnp.asarray(FLIP_PERM)
    xy2 = jnp.where(flip, xy2[perm], xy2)
    vis2 = jnp.where(flip, vis[perm], vis)
    if img.shape[-1] == 3:
        b = d.uniform((), 1 - cfg.brightness, 1 + cfg.brightness)
        ct = d.uniform((), 1 - cfg.contrast, 1 + cfg.contrast)
        st = d.uniform((), 1 - cfg.saturation, 1 + cfg.saturation)
        grey = jnp.mean(out, -1, keepdims=True)
        out = grey + (out - grey) * st
        out = (out - out.mean()) * ct + out.mean()
        out = jnp.clip(out * b, 0.0, 1.0)
    return {**ex, "image": out, "joints": xy2, "visible": vis2}


# --------------------------------------------------------------------------- SLP crops

class CropCache:
    """The crops of an `SLPDataset` selection, decoded once.

    `arrays`: `rgb [N, S, S, 3]` uint8, `depth [N, S, S, 1]` float32 metres, `joints [N, K, 2]`
    crop px, `joints_frame [N, K, 2]` depth-frame px, `visible [N, K]`, `box [N, 3]`,
    `cover [N]`, `subject [N]`, `frame [N]`, `joint_z [N, K]` (metres: the full frame's depth
    under each true joint, `datasets.joint_depths`; 0 = unknown), `focal [N]` (the depth
    camera's fx: `synth.npz`'s, else SLP's). With `cache_dir`, they are stored as
    `crops_<hash>.npz` there and read back next time (allow_pickle=False)."""

    def __init__(self, root, *, split: str = "train", lab: str = "danaLab", covers=COVERS, subjects=None,
                 size: int = 128, padding: float = 1.2, cache_dir=None, progress: bool = True):
        root = Path(root)
        if not (root / lab).is_dir():
            raise FileNotFoundError(missing_data_message(root))
        spec = dict(root=str(root.resolve()), split=split, lab=lab, covers=list(covers),
                    subjects=None if subjects is None else [int(s) for s in subjects], size=size, padding=padding,
                    version=3)
        self.spec = spec
        digest = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
        path = Path(cache_dir) / f"crops_{digest}.npz" if cache_dir else None
        if path is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    self.arrays = {k: z[k] for k in z.files}
                return
            except Exception:  # noqa: BLE001 - a cache cut by a kill: rebuild it
                path.unlink()
        ds = SLPDataset(root, split=split, covers=covers, lab=lab, subjects=subjects)
        if len(ds) == 0:
            raise FileNotFoundError(f"SLP: no {split} examples under {root / lab} (subjects {subjects or split}); "
                                    + missing_data_message(root))

        def one(i):
            ex = ds[i]
            c = crop_example(ex, size, padding)
            rgb = np.clip(np.round(c["rgb"] * 255.0), 0, 255).astype(np.uint8)
            ext = ex.get("extras") or {}
            focal = float(ext["depth_K"][0, 0]) if "depth_K" in ext else SLP_DEPTH_FOCAL
            return dict(rgb=rgb, depth=c["depth"].astype(np.float32), joints=c["joints"],
                        joints_frame=ex["joints"].astype(np.float32), visible=c["visible"].astype(np.float32),
                        box=c["box"], cover=c["cover"], subject=c["subject"], frame=c["frame"],
                        joint_z=joint_depths(ex["depth"], ex["joints"]), focal=np.float32(focal))
        with ThreadPoolExecutor(2) as pool:
            rows = list(tqdm(pool.map(one, range(len(ds))), total=len(ds), desc=f"caching {split} crops",
                             disable=not progress))
        self.arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **self.arrays)
            tmp.rename(path)

    def __len__(self) -> int:
        return len(self.arrays["joints"])


class EpochOrder:
    """The order a `DataSource` visits `n` examples in, `batch_size` a step, deterministic by step.

    Epoch `e` visits the examples in `permutation(fold_in(key(seed), e), n)` (`shuffle=False`:
    in order); step `t` is step `t % spe` of epoch `t // spe` (`spe = n // batch_size`, the
    remainder of each epoch is dropped) and takes the epoch's positions `b*B:(b+1)*B`.
    Example keys are `fold_in(fold_in(key(seed), e), position)`, so a shard `[lo, hi)` of the
    batch gets the same keys whichever process makes it."""

    def __init__(self, n: int, batch_size: int, seed: int = 0, shuffle: bool = True, what: str = "examples"):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if batch_size > n:
            raise ValueError(f"batch_size {batch_size} is larger than the {n} {what}")
        self.n, self.B, self.shuffle = int(n), int(batch_size), shuffle
        self.spe = self.n // self.B
        self.key = jax.random.PRNGKey(seed)
        self._perm: dict[int, np.ndarray] = {}

    def _epoch(self, step: int) -> tuple[int, int]:
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        return divmod(int(step), self.spe)

    def position(self, step: int) -> dict:
        """`{"epoch", "example"}`: where step `step` starts (what a checkpoint records)."""
        e, b = self._epoch(step)
        return {"epoch": e, "example": b * self.B}

    def permutation(self, epoch: int) -> np.ndarray:
        """`[n]` example indices in the order epoch `epoch` visits them."""
        if epoch not in self._perm:  # one epoch cached at a time
            p = (np.asarray(jax.random.permutation(jax.random.fold_in(self.key, epoch), self.n)) if self.shuffle
                 else np.arange(self.n))
            self._perm = {epoch: p}
        return self._perm[epoch]

    def indices(self, step: int, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """`[hi - lo]` example indices of rows `[lo, hi)` of step `step`'s batch."""
        return self.permutation(self._epoch(step)[0])[self.positions(step, lo, hi)]

    def positions(self, step: int, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """`[hi - lo]` positions within the epoch of rows `[lo, hi)` of step `step`'s batch."""
        _, b = self._epoch(step)
        hi = self.B if hi is None else hi
        if not 0 <= lo <= hi <= self.B:
            raise ValueError(f"rows [{lo}, {hi}) are not inside a batch of {self.B}")
        return np.arange(b * self.B + lo, b * self.B + hi)

    def keys(self, step: int, lo: int = 0, hi: int | None = None) -> jax.Array:
        """`[hi - lo, 2]` per-example keys of rows `[lo, hi)` of step `step`'s batch."""
        e, _ = self._epoch(step)
        ke = jax.random.fold_in(self.key, e)
        return jax.vmap(lambda p: jax.random.fold_in(ke, p))(jnp.asarray(self.positions(step, lo, hi), jnp.uint32))


class ArraySource:
    """In-memory arrays (equal first dimension `N`) in `EpochOrder`: `batch(step, lo, hi)`
    -> the same keys, `[hi - lo, ...]` each."""

    def __init__(self, arrays: dict, batch_size: int, seed: int = 0):
        lens = {k: len(v) for k, v in arrays.items()}
        if not lens or len(set(lens.values())) != 1:
            raise ValueError(f"ArraySource needs arrays with one common first dimension, got {lens}")
        self.arrays = arrays
        self.order = EpochOrder(next(iter(lens.values())), batch_size, seed, what="training examples")
        self.position = self.order.position

    def batch(self, step: int, lo: int, hi: int) -> dict:
        idx = self.order.indices(step, lo, hi)
        return {k: v[idx] for k, v in self.arrays.items()}


class KeypointSource:
    """Augmented crops with Gaussian heatmap targets, deterministic by step.

    Epoch `e` visits the examples in `permutation(fold_in(key(seed), e))`; step `t` of the
    epoch takes positions `t*B:(t+1)*B`; example keys are `fold_in(fold_in(key, e), position)`.
    `batch(step, lo, hi)` -> `image [b, S, S, C]` (network input), `heatmaps [b, h, h, K]`,
    `weights [b, K]`, `joints [b, K, 2]` (heatmap px).
    `modality`: "rgb" or "depth". `label_fraction` keeps a seeded subset of the examples.
    `use_visible`: weight joints by the label flag (off by default: SLP labels occluded joints
    and finding them under a cover is the task)."""

    def __init__(self, cache: CropCache, modality: str, batch_size: int, seed: int = 0, heatmap_size=None,
                 sigma: float | None = None, aug: AugConfig = AugConfig(), label_fraction: float = 1.0,
                 use_visible: bool = False):
        if modality not in ("rgb", "depth"):
            raise ValueError(f"modality must be 'rgb' or 'depth', got {modality!r}")
        if not 0 < label_fraction <= 1:
            raise ValueError(f"label_fraction must be in (0, 1], got {label_fraction}")
        a = cache.arrays
        n_all = len(a["joints"])
        keep = np.arange(n_all)
        if label_fraction < 1:
            sel = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed + 7919), n_all))
            keep = np.sort(sel[: max(1, int(round(label_fraction * n_all)))])
        self.images = a["rgb"][keep] if modality == "rgb" else a["depth"][keep]
        self.joints, self.visible = a["joints"][keep], a["visible"][keep]
        self.n = len(keep)
        self.order = EpochOrder(self.n, batch_size, seed, what="training examples")
        self.position = self.order.position
        self.modality, self.B, self.seed = modality, batch_size, seed
        self.S = self.images.shape[1]
        self.h = heatmap_size or self.S // 4
        self.sigma = sigma if sigma is not None else 2.0 * self.h / 64.0
        self.aug, self.use_visible = aug, use_visible
        self._fn = jax.jit(self._make)

    def _make(self, keys, image, joints, visible):
        rgb = self.modality == "rgb"

        def one(k, im, xy, v):
            im = im.astype(jnp.float32) / 255.0 if rgb else im
            ex = augment_keypoints(k, {"image": im, "joints": xy, "visible": v}, self.aug)
            hxy = input_to_heatmap(ex["joints"], self.S, self.h)
            inside = jnp.all((hxy >= -0.5) & (hxy < self.h - 0.5), -1).astype(jnp.float32)
            w = inside * (ex["visible"] if self.use_visible else 1.0)
            hm = draw_heatmaps(hxy, jnp.ones_like(w), self.h, self.sigma)
            return ex["image"], hm, w, hxy
        im, hm, w, hxy = jax.vmap(one)(keys, image, joints, visible)
        im = network_rgb(im) if rgb else network_depth(im)
        return {"image": im, "heatmaps": hm, "weights": w, "joints": hxy}

    def batch(self, step: int, lo: int, hi: int) -> dict:
        idx = self.order.indices(step, lo, hi)
        return jax.device_get(self._fn(self.order.keys(step, lo, hi), self.images[idx], self.joints[idx],
                                       self.visible[idx]))


def eval_inputs(cache: CropCache, modality: str) -> np.ndarray:
    """The network inputs of every cached crop, unaugmented: `[N, S, S, C]`."""
    a = cache.arrays
    if modality == "rgb":
        return np.asarray(network_rgb(a["rgb"].astype(np.float32) / 255.0))
    return np.concatenate([np.asarray(network_depth(a["depth"][i:i + 256])) for i in range(0, len(a["depth"]), 256)])


# --------------------------------------------------------------------------- unlabeled depth

def load_depth_frames(root, num_frames: int | None, size: tuple[int, int], seed: int = 0, progress: bool = True,
                      split: str = "train") -> np.ndarray:
    """Unlabeled depth frames `[N, H, W]` metres, resized (nearest) to `size = (H, W)`: a
    `DepthFolder` of PNG/npy images, or the depth frames of an SLP-layout tree (labels
    ignored; every cover). `num_frames` keeps a seeded subset (None: all)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(missing_data_message(root))
    if (root / "danaLab").is_dir() or (root / "simLab").is_dir():
        ds = SLPDataset(root, split=split, modalities=("depth",),
                        lab="danaLab" if (root / "danaLab").is_dir() else "simLab")
        n = len(ds)
        get = lambda i: ds[i]["depth"]  # noqa: E731
    else:
        df = DepthFolder(root)
        n = len(df)
        get = df.__getitem__
    if n == 0:
        raise FileNotFoundError(f"no depth frames under {root}")
    idx = np.arange(n)
    if num_frames is not None and num_frames < n:
        idx = np.sort(np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), n))[:num_frames])

    def one(i):
        return cv2.resize(get(int(i)), (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    with ThreadPoolExecutor(2) as pool:
        frames = list(tqdm(pool.map(one, idx), total=len(idx), desc="reading depth frames", disable=not progress))
    return np.stack(frames).astype(np.float32)


class DepthFrameSource:
    """Two augmented SimSiam views per frame: `batch(step, lo, hi)` -> `view1`, `view2`
    `[b, S, S, 1]` (network input). Deterministic by step like `KeypointSource`."""

    def __init__(self, frames: np.ndarray, batch_size: int, aug_cfg, seed: int = 0):
        from patient_jax.models.simsiam import augment_depth

        self.frames, self.B = frames, batch_size
        self.n = len(frames)
        self.order = EpochOrder(self.n, batch_size, seed, what="depth frames")
        self.position = self.order.position

        def make(keys, d):
            def one(k, x):
                k1, k2 = jax.random.split(k)
                return augment_depth(k1, x, aug_cfg), augment_depth(k2, x, aug_cfg)
            v1, v2 = jax.vmap(one)(keys, d)
            return {"view1": network_depth(v1), "view2": network_depth(v2)}
        self._fn = jax.jit(make)

    def batch(self, step: int, lo: int, hi: int) -> dict:
        return jax.device_get(self._fn(self.order.keys(step, lo, hi), self.frames[self.order.indices(step, lo, hi)]))
