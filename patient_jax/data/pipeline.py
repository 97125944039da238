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

from data_synth.pairs import PairConfig, check_residuals, clean_heatmaps, draw_heatmaps, sample_pairs
from data_synth.slp_layout import COVERS, DEPTH_FOCAL, DEPTH_K, SPLITS, split_subjects
from patient_jax.data.augment import AugConfig, augment_depth, augment_keypoints, out_size
from patient_jax.data.inputs import HEIGHT_RANGE, check_depth_input, network_depth, network_height, network_rgb
from patient_jax.data.readers import DepthFolder, SLPDataset, crop_example, joint_depths
from patient_jax.geometry.camera import input_to_heatmap
from patient_jax.geometry.table import PLANE_BELOW, PLANE_STRIDE, table_height

__all__ = ["CropCache", "EpochOrder", "KeypointSource", "ArraySource", "DepthFrameSource", "load_depth_frames",
           "eval_inputs", "depth_crops", "missing_data_message", "pair_config", "held_out_pairs", "read_jitter", "JITTER_KEYS",
           "read_residuals", "RESIDUAL_KEYS"]


def missing_data_message(root) -> str:
    return (f"no SLP-layout data at {root}. Render a synthetic tree with\n"
            f"  patient-jax synth-slp --subjects 1-30 --frames 12 --out {root}\n"
            f"  patient-jax synth-slp --subjects 81-90 --frames 6 --out {root}    # the validation split\n"
            f"  patient-jax synth-slp --subjects 91-102 --frames 6 --out {root}   # the test split\n"
            f"or put the real SLP dataset there ({root}/danaLab/00001/..., see README), "
            f"or pass --set data_root=PATH")


class CropCache:
    """The crops of an `SLPDataset` selection, decoded once.

    `arrays`: `rgb [N, S, S, 3]` uint8, `depth [N, S, S, 1]` float32 metres, `height [N, S, S, 1]`
    float32 metres above the frame's fitted mattress plane (`geometry.table.table_height` on the
    full frame with its own intrinsics, `plane` = (stride, below); 0 where missing), `joints [N, K, 2]`
    crop px, `joints_frame [N, K, 2]` depth-frame px, `visible [N, K]`, `box [N, 3]` (the nominal
    crop: `padding` x the joints' box; the images span `context` x it, `crop_example`),
    `cover [N]`, `subject [N]`, `frame [N]`, `joint_z [N, K]` (metres: the full frame's depth
    under each true joint, `datasets.joint_depths`; 0 = unknown), `focal [N]` (the depth
    camera's fx: `synth.npz`'s, else SLP's). With `cache_dir`, they are stored as
    `crops_<hash>.npz` there and read back next time (allow_pickle=False)."""

    def __init__(self, root, *, split: str = "train", lab: str = "danaLab", covers=COVERS, subjects=None,
                 size: int = 128, padding: float = 1.2, context: float = 1.0, plane=(PLANE_STRIDE, PLANE_BELOW),
                 cache_dir=None, progress: bool = True):
        root = Path(root)
        if not (root / lab).is_dir():
            raise FileNotFoundError(missing_data_message(root))
        if context < 1:
            raise ValueError(f"CropCache: context must be >= 1, got {context}")
        self.context = float(context)
        spec = dict(root=str(root.resolve()), split=split, lab=lab, covers=list(covers),
                    subjects=None if subjects is None else [int(s) for s in subjects], size=size, padding=padding,
                    context=self.context, plane=[int(plane[0]), float(plane[1])], version=4)
        self.spec = spec
        digest = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
        path = Path(cache_dir) / f"crops_{digest}.npz" if cache_dir else None
        if path is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    self.arrays = {k: z[k] for k in z.files}
                self.size = self.arrays["rgb"].shape[1]
                return
            except Exception:  # noqa: BLE001 - a cache cut by a kill: rebuild it
                path.unlink()
        ds = SLPDataset(root, split=split, covers=covers, lab=lab, subjects=subjects)
        if len(ds) == 0:
            raise FileNotFoundError(f"SLP: no {split} examples under {root / lab} (subjects {subjects or split}); "
                                    + missing_data_message(root))

        heights = jax.jit(lambda d, K: table_height(d, K, stride=int(plane[0]), below=float(plane[1]))[0])

        def one(i):
            ex = ds[i]
            ext = ex.get("extras") or {}
            K = np.asarray(ext["depth_K"], np.float32) if "depth_K" in ext else DEPTH_K
            focal = float(K[0, 0]) if "depth_K" in ext else DEPTH_FOCAL
            ex = {**ex, "height": np.asarray(heights(ex["depth"], K), np.float32)}
            c = crop_example(ex, size, padding, self.context)
            rgb = np.clip(np.round(c["rgb"] * 255.0), 0, 255).astype(np.uint8)
            return dict(rgb=rgb, depth=c["depth"].astype(np.float32), height=c["height"].astype(np.float32),
                        joints=c["joints"],
                        joints_frame=ex["joints"].astype(np.float32), visible=c["visible"].astype(np.float32),
                        box=c["box"], cover=c["cover"], subject=c["subject"], frame=c["frame"],
                        joint_z=joint_depths(ex["depth"], ex["joints"]), focal=np.float32(focal))
        with ThreadPoolExecutor(2) as pool:
            rows = list(tqdm(pool.map(one, range(len(ds))), total=len(ds), desc=f"caching {split} crops",
                             disable=not progress))
        self.arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        self.size = size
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
    `modality`: "rgb" or "depth"; `depth_input` the depth network's input (`data.inputs`:
    "table" height above the table and validity, or "median"). The crops are cached with
    `cache.context` around them; `aug` draws the jitter from it and outputs `S = size / context`.
    `label_fraction` keeps a seeded subset of the examples.
    `use_visible`: weight joints by the label flag (off by default: SLP labels occluded joints
    and finding them under a cover is the task)."""

    def __init__(self, cache: CropCache, modality: str, batch_size: int, seed: int = 0, heatmap_size=None,
                 sigma: float | None = None, aug: AugConfig = AugConfig(), label_fraction: float = 1.0,
                 use_visible: bool = False, depth_input: str = "table"):
        if modality not in ("rgb", "depth"):
            raise ValueError(f"modality must be 'rgb' or 'depth', got {modality!r}")
        self.depth_input = check_depth_input(depth_input, "KeypointSource")
        if abs(aug.context - cache.context) > 1e-6:
            aug = dataclasses.replace(aug, context=cache.context)
        if not 0 < label_fraction <= 1:
            raise ValueError(f"label_fraction must be in (0, 1], got {label_fraction}")
        a = cache.arrays
        n_all = len(a["joints"])
        keep = np.arange(n_all)
        if label_fraction < 1:
            sel = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed + 7919), n_all))
            keep = np.sort(sel[: max(1, int(round(label_fraction * n_all)))])
        self.images = a["rgb"][keep] if modality == "rgb" else depth_crops(cache, self.depth_input)[keep]
        self.joints, self.visible = a["joints"][keep], a["visible"][keep]
        self.n = len(keep)
        self.order = EpochOrder(self.n, batch_size, seed, what="training examples")
        self.position = self.order.position
        self.modality, self.B, self.seed = modality, batch_size, seed
        self.S = out_size(aug, self.images.shape[1])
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
        if rgb:
            im = network_rgb(im)
        else:
            im = network_height(im[..., :1], im[..., 1:]) if self.depth_input == "table" else network_depth(im)
        return {"image": im, "heatmaps": hm, "weights": w, "joints": hxy}

    def batch(self, step: int, lo: int, hi: int) -> dict:
        idx = self.order.indices(step, lo, hi)
        return jax.device_get(self._fn(self.order.keys(step, lo, hi), self.images[idx], self.joints[idx],
                                       self.visible[idx]))


def depth_crops(cache: CropCache, depth_input: str = "table") -> np.ndarray:
    """The depth crops as the detector's and SimSiam's sources hold them, before augmentation
    and normalisation: `[N, S, S, 2]` height above the table (metres) and validity for
    "table", `[N, S, S, 1]` depth (metres, 0 = missing) for "median"."""
    a = cache.arrays
    if check_depth_input(depth_input, "depth_crops") == "table":
        return np.concatenate([a["height"], (a["depth"] > 0).astype(np.float32)], -1)
    return a["depth"]


def eval_inputs(cache: CropCache, modality: str, depth_input: str = "table") -> np.ndarray:
    """The network inputs of every cached crop, unaugmented: `[N, S, S, C]` (a cache without
    context: `context = 1`)."""
    if cache.context != 1:
        raise ValueError(f"eval_inputs: the crops were cached with context {cache.context}; evaluation crops need 1")
    a = cache.arrays
    if modality == "rgb":
        return np.asarray(network_rgb(a["rgb"].astype(np.float32) / 255.0))
    if check_depth_input(depth_input, "eval_inputs") == "table":
        return np.asarray(network_height(a["height"], a["depth"] > 0))
    return np.concatenate([np.asarray(network_depth(a["depth"][i:i + 256])) for i in range(0, len(a["depth"]), 256)])


def load_depth_frames(root, num_frames: int | None, size: tuple[int, int], seed: int = 0, progress: bool = True,
                      split: str = "train", depth_input: str = "median") -> np.ndarray:
    """Unlabeled depth frames `[N, H, W]` metres, resized (nearest) to `size = (H, W)`: a
    `DepthFolder` of PNG/npy images, or the depth frames of an SLP-layout tree (labels
    ignored; every cover). `num_frames` keeps a seeded subset (None: all). With
    `depth_input="table"`: `[N, H, W, 2]`, each frame's height above its fitted mattress plane
    and validity (`geometry.table.table_height` on the full frame, with the SLP tree's
    intrinsics or SLP's own for a depth folder), then resized."""
    check_depth_input(depth_input, "load_depth_frames")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(missing_data_message(root))
    where = ""
    if (root / "danaLab").is_dir() or (root / "simLab").is_dir():
        lab = "danaLab" if (root / "danaLab").is_dir() else "simLab"
        ds = SLPDataset(root, split=split, modalities=("depth",), lab=lab)
        n = len(ds)
        if (lab, split) in SPLITS:
            span = split_subjects(lab, split)
            where = f" in {lab}'s {split} split (subjects {span[0]}-{span[-1]})"

        def get(i):
            ex = ds[i]
            ext = ex.get("extras") or {}
            return ex["depth"], (np.asarray(ext["depth_K"], np.float32) if "depth_K" in ext else DEPTH_K)
    else:
        df = DepthFolder(root)
        n = len(df)

        def get(i):
            return df[i], DEPTH_K
    if n == 0:
        raise FileNotFoundError(f"no depth frames under {root}{where}")
    idx = np.arange(n)
    if num_frames is not None and num_frames < n:
        idx = np.sort(np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), n))[:num_frames])

    heights = jax.jit(lambda d, K: table_height(d, K)[0])

    def one(i):
        d, K = get(int(i))
        if depth_input == "table":
            d = np.stack([np.asarray(heights(d, K)), (d > 0).astype(np.float32)], -1)
        return cv2.resize(d, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    with ThreadPoolExecutor(2) as pool:
        frames = list(tqdm(pool.map(one, idx), total=len(idx), desc="reading depth frames", disable=not progress))
    return np.stack(frames).astype(np.float32)


HEIGHT_SHIFT = 2.0  # metres: heights (clipped to HEIGHT_RANGE) lifted above 0 for augment_depth's 0 = missing


class DepthFrameSource:
    """Two augmented SimSiam views per frame or crop: `batch(step, lo, hi)` -> `view1`, `view2`
    `[b, S, S, C]` (network input). Deterministic by step like `KeypointSource`. Frames
    `[N, H, W]` metres (`depth_input="median"`) or `[N, H, W, 2]` height and validity
    ("table": the heights, clipped to the network's `HEIGHT_RANGE` and lifted by `HEIGHT_SHIFT`
    so that 0 still marks missing, go through the same `augment_depth`)."""

    def __init__(self, frames: np.ndarray, batch_size: int, aug_cfg, seed: int = 0, depth_input: str = "median"):
        table = check_depth_input(depth_input, "DepthFrameSource") == "table"
        if table != (frames.ndim == 4):
            raise ValueError(f"DepthFrameSource: depth_input {depth_input!r} needs frames "
                             f"{'[N, H, W, 2]' if table else '[N, H, W]'}, got {frames.shape}")
        if table:
            # the network's own input range (network_height clips to it): a crop's floor, or a wall
            # metres below the table, reads HEIGHT_RANGE[0] as it does in the detector's input
            h = np.clip(frames[..., 0], *HEIGHT_RANGE)
            frames = np.where(frames[..., 1] > 0, h + HEIGHT_SHIFT, 0.0).astype(np.float32)
        self.frames, self.B = frames, batch_size
        self.n = len(frames)
        self.order = EpochOrder(self.n, batch_size, seed, what="depth frames")
        self.position = self.order.position

        def make(keys, d):
            def one(k, x):
                k1, k2 = jax.random.split(k)
                return augment_depth(k1, x, aug_cfg), augment_depth(k2, x, aug_cfg)
            v1, v2 = jax.vmap(one)(keys, d)
            if table:
                enc = [network_height(v - HEIGHT_SHIFT, v > 0) for v in (v1, v2)]
            else:
                enc = [network_depth(v) for v in (v1, v2)]
            return {"view1": enc[0], "view2": enc[1]}
        self._fn = jax.jit(make)

    def batch(self, step: int, lo: int, hi: int) -> dict:
        return jax.device_get(self._fn(self.order.keys(step, lo, hi), self.frames[self.order.indices(step, lo, hi)]))


JITTER_KEYS = ("shift_mean", "shift_std", "log_scale_mean", "log_scale_std")


def read_jitter(path) -> dict:
    """The crop jitter of a `finder_errors.json` (`evaluate.finder.measure_finder`): its
    `"jitter"` entry, `{shift_mean [2], shift_std [2], log_scale_mean, log_scale_std}` in
    units of the nominal crop's side (`data.augment.AugConfig`'s fields)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"crop_jitter: no finder errors at {path}; measure them with "
                                f"python experiments/measure_finder.py --data ROOT --out DIR")
    try:
        j = json.loads(path.read_text())["jitter"]
        out = {"shift_mean": tuple(float(x) for x in j["shift_mean"]), "shift_std": tuple(float(x) for x in j["shift_std"]),
               "log_scale_mean": float(j["log_scale_mean"]), "log_scale_std": float(j["log_scale_std"])}
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"crop_jitter: {path} is not a finder_errors.json with a 'jitter' entry of {JITTER_KEYS}: "
                         f"{type(e).__name__}: {e}") from None
    if len(out["shift_mean"]) != 2 or len(out["shift_std"]) != 2 or min(out["shift_std"]) < 0 \
            or out["log_scale_std"] < 0:
        raise ValueError(f"crop_jitter: {path}: shift_mean and shift_std need 2 values each, the stds >= 0; got {out}")
    return out


RESIDUAL_KEYS = ("error", "confidence", "conf_ref")


def read_residuals(path) -> dict:
    """A `detector_errors.npz` (`evaluate.detector_errors.measure_detectors`, read with
    allow_pickle=False): `{"error" [N, K, 2] (units of the keypoints' crop side), "confidence"
    [N, K], "conf_ref" (float)}`, what the mesh regressor's pairs draw their noise from."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"noise_from: no detector errors at {path}; measure them with "
                                f"python experiments/measure_detectors.py --runs RUNS --data ROOT --out DIR")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in RESIDUAL_KEYS}
    except Exception as e:  # noqa: BLE001 - any unreadable or incomplete file
        raise ValueError(f"noise_from: {path} is not a detector_errors.npz with {RESIDUAL_KEYS}: "
                         f"{type(e).__name__}: {e}") from None
    res = check_residuals({"error": out["error"], "confidence": out["confidence"]})
    ref = float(out["conf_ref"])
    if not np.isfinite(ref) or ref <= 0:
        raise ValueError(f"noise_from: {path}: conf_ref must be a positive number, got {ref}")
    return {"error": np.asarray(res["error"]), "confidence": np.asarray(res["confidence"]), "conf_ref": ref}


def pair_config(heatmap_size: int = 64, clean: bool = False, residual_ratio: float = 0.0,
                conf_ref: float = 0.0) -> PairConfig:
    """The mesh regressor's synthetic pairs at `heatmap_size` (Gaussians of width 2 and a
    keypoint jitter of 2 px at 64, scaled). `clean`: heatmaps of the exact keypoints (no
    jitter, dropout, swaps or outliers; the held-out sets and `augment=false`).
    `residual_ratio`, `conf_ref`: the share of pairs drawn from measured residuals
    (`read_residuals`) and their confidence scale."""
    c = PairConfig(heatmap_size=heatmap_size, input_size=heatmap_size * 4, sigma=2.0 * heatmap_size / 64,
                   jitter_px=2.0 * heatmap_size / 64, residual_ratio=0.0 if clean else residual_ratio,
                   conf_ref=conf_ref)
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
