"""Training inputs: cached SLP crops and the deterministic data sources the training loop
reads (`patient_jax.train.loop.DataSource`).

Letters: N examples, B batch, S crop (input) size, h heatmap size (S / 4), K = 14 joints,
H x W depth frame.

The crops follow `geometry.camera`'s pixel convention.

- `CropCache`: an `SLPDataset` split decoded, warped into the depth frame and cropped once,
  kept in memory and as an `.npz` in the workdir (no pickle).
- `EpochOrder`: which examples (and which per-example keys) step `t` takes: a seeded
  permutation per epoch, so that any step can be rebuilt from its number (exact resume).
- `KeypointSource`: cached crops in that order, augmented (`data.augment`), with Gaussian
  targets. `DepthFrameSource`: two SimSiam views of unlabeled depth frames. `ArraySource`:
  plain in-memory arrays (the fusion classifier's features).
- `pair_config(heatmap_size)`: the mesh regressor's synthetic pairs (`data_synth.PairConfig`), and
  `held_out_pairs`: a regressor run's evaluation set.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from data_synth.pairs import PairConfig, clean_heatmaps, draw_heatmaps, sample_pairs
from data_synth.slp_layout import COVERS, DEPTH_FOCAL
from patient_jax.data.augment import AugConfig, augment_depth, augment_keypoints
from patient_jax.data.inputs import network_depth, network_rgb
from patient_jax.data.readers import DepthFolder, SLPDataset, crop_example, joint_depths
from patient_jax.geometry.camera import input_to_heatmap

__all__ = ["CropCache", "EpochOrder", "KeypointSource", "ArraySource", "DepthFrameSource", "load_depth_frames",
           "eval_inputs", "missing_data_message", "pair_config", "held_out_pairs"]


def missing_data_message(root) -> str:
    return (f"no SLP-layout data at {root}. Render a synthetic tree with\n"
            f"  patient-jax synth-slp --subjects 1-30 --frames 12 --out {root}\n"
            f"  patient-jax synth-slp --subjects 81-90 --frames 6 --out {root}    # the validation split\n"
            f"  patient-jax synth-slp --subjects 91-102 --frames 6 --out {root}   # the test split\n"
            f"or put the real SLP dataset there ({root}/danaLab/00001/..., see README), "
            f"or pass --set data_root=PATH")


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
            focal = float(ext["depth_K"][0, 0]) if "depth_K" in ext else DEPTH_FOCAL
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


def pair_config(heatmap_size: int = 64, clean: bool = False) -> PairConfig:
    """The mesh regressor's synthetic pairs at `heatmap_size` (Gaussians of width 2 and a
    keypoint jitter of 2 px at 64, scaled). `clean`: heatmaps of the exact keypoints (no
    jitter, dropout, swaps or outliers; the held-out sets and `augment=false`)."""
    c = PairConfig(heatmap_size=heatmap_size, input_size=heatmap_size * 4, sigma=2.0 * heatmap_size / 64,
                   jitter_px=2.0 * heatmap_size / 64)
    if clean:
        c = dataclasses.replace(c, jitter_px=0.0, dropout_prob=0.0, swap_prob=0.0, outlier_prob=0.0,
                                amplitude_range=(1.0, 1.0), sigma_range=(1.0, 1.0))
    return c


def held_out_pairs(body, heatmap_size: int, seed: int, n: int, chunk: int) -> dict:
    """A regressor run's held-out set: `n` pairs of key `seed` through the training stream's
    compiled sampler (`chunk` its batch size); `heatmaps` with the training augmentation,
    `clean_heatmaps` drawn from the exact keypoints (what the clean config samples)."""
    test = sample_pairs(jax.random.PRNGKey(seed), body, pair_config(heatmap_size), n, chunk=chunk)
    test["clean_heatmaps"] = np.asarray(clean_heatmaps(test, pair_config(heatmap_size)))
    return test
