"""Readers: the SLP layout (the real dataset and ours) and folders of unlabeled depth images.

Letters: B batch, H x W image (depth frame 512 x 424), S crop size, K = 14 joints.

`SLPDataset` reads `{root}/{danaLab|simLab}/{subject:05d}/...` (see
`data_synth.slp`, `data_synth.slp_layout` and REFERENCE.md). Each example is in the depth
camera's frame: the depth image (metres), the RGB image warped into it with SLP's
homographies (`inv(PTr_depth) @ PTr_RGB`), and the 14 joints: the RGB
joints pushed through the same homography, as SLP defines them (0-based
pixels). Our synthetic folders add `synth.npz` extras (exact depth-camera
joints, SMPL parameters, cameras) under `extras`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Iterator

import cv2
import jax
import numpy as np
from scipy.io import loadmat

from data_synth.slp_layout import COVERS, DEPTH_SIZE, LABS, PER_SUBJECT_EXTRAS, split_subjects, subject_dir
from patient_jax.geometry.camera import apply_homography, box_affine

__all__ = ["SLPDataset", "DepthFolder", "crop_example", "joint_depths", "load_npy"]


def load_npy(path: Path, what: str) -> np.ndarray:
    """A `.npy` file without pickle; a clear error naming `what` for a missing or corrupt one."""
    if not path.is_file():
        raise FileNotFoundError(f"SLP: missing {what}: {path}")
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any parse failure is a corrupt file
        raise ValueError(f"SLP: cannot read {what} {path}: {e}") from None


def _load_joints(path: Path, frames_hint: int | None = None) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"SLP: missing joint labels: {path}")
    try:
        m = loadmat(path)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"SLP: cannot read {path}: {e}") from None
    if "joints_gt" not in m:
        raise ValueError(f"SLP: {path} has no 'joints_gt' (keys: {sorted(k for k in m if not k.startswith('__'))})")
    j = np.asarray(m["joints_gt"], np.float64)
    if j.ndim == 2:
        j = j[..., None]
    if j.ndim != 3 or j.shape[:2] != (3, 14):
        raise ValueError(f"SLP: joints_gt in {path} must be [3, 14, frames], got {j.shape}")
    return j


def _visible_value(flags: np.ndarray) -> int:
    """The flag value meaning visible: the one most joints carry (ties: 1)."""
    return 1 if np.mean(np.asarray(flags) != 0) >= 0.5 else 0


class SLPDataset:
    """Examples of an SLP-layout folder (real SLP or `patient-jax synth-slp`).

    Args:
      root: the folder that holds `danaLab/` and/or `simLab/`.
      split: "train" (danaLab 1-80), "val" (danaLab 81-90), "test" (danaLab 91-102, or simLab)
        or "all" (`data_synth.slp_layout.SPLITS`).
      covers: cover conditions to include.
      modalities: any of ("rgb", "depth").
      lab: "danaLab" or "simLab".
      subjects: explicit subject ids (overrides the split).

    `ds[i]` is a dict: `depth [H, W]` float32 metres (0 = missing), `rgb [H, W, 3]`
    uint8 warped into the depth frame, `joints [K, 2]` (0-based depth-frame px),
    `visible [K]` (1 = visible, from the label's flag row), `joints_rgb [K, 2]` (RGB px),
    `cover`, `subject`, `frame`, and `extras` (ours only: `synth.npz` entries for that frame).

    LSP-style files disagree on which flag value means occluded, so it is read from the
    data: over the selected subjects' files, the value most joints carry means visible
    (most labelled joints of a lying patient are visible), kept as `visible_value`
    (1, as synth-slp writes, or 0). Nonzero flags count as 1.
    """

    def __init__(self, root, split: str = "train", covers=COVERS, modalities=("rgb", "depth"),
                 lab: str = "danaLab", subjects=None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"SLP root not found: {self.root}")
        if lab not in LABS:
            raise ValueError(f"lab must be one of {LABS}, got {lab!r}")
        bad = [c for c in covers if c not in COVERS]
        if bad or not covers:
            raise ValueError(f"covers must be a non-empty subset of {COVERS}, got {covers}")
        badm = [m for m in modalities if m not in ("rgb", "depth")]
        if badm or not modalities:
            raise ValueError(f"modalities must be a non-empty subset of ('rgb', 'depth'), got {modalities}")
        labdir = self.root / lab
        if not labdir.is_dir():
            raise FileNotFoundError(f"SLP: no {lab}/ folder under {self.root}")
        present = sorted(int(p.name) for p in labdir.iterdir() if p.is_dir() and re.fullmatch(r"\d{5}", p.name))
        if subjects is not None:
            wanted = [int(s) for s in subjects]
            missing = [s for s in wanted if s not in present]
            if missing:
                raise FileNotFoundError(f"SLP: subjects {missing} not found under {labdir}")
        elif split == "all":
            wanted = present
        else:
            wanted = [s for s in present if s in split_subjects(lab, split)]
        self.lab, self.covers, self.modalities = lab, tuple(covers), tuple(modalities)
        self.labdir = labdir
        self._subj = {}
        self.index = []
        flags = []
        for s in wanted:
            sdir = subject_dir(self.root, lab, s)
            joints = _load_joints(sdir / "joints_gt_RGB.mat")
            h_rgb = load_npy(sdir / "align_PTr_RGB.npy", "homography")
            h_depth = load_npy(sdir / "align_PTr_depth.npy", "homography")
            for name, h in (("align_PTr_RGB.npy", h_rgb), ("align_PTr_depth.npy", h_depth)):
                if h.shape != (3, 3) or not np.all(np.isfinite(h)):
                    raise ValueError(f"SLP: {sdir / name} must be a finite 3 x 3 homography, got shape {h.shape}")
            extras = None
            if (sdir / "synth.npz").is_file():
                with np.load(sdir / "synth.npz", allow_pickle=False) as z:
                    extras = {k: z[k] for k in z.files}
            self._subj[s] = dict(dir=sdir, joints=joints, rgb2depth=np.linalg.inv(h_depth) @ h_rgb, extras=extras)
            n = joints.shape[2]
            flags.append(joints[2].ravel())
            for c in self.covers:
                for f in range(1, n + 1):
                    self.index.append((s, c, f))
        self.visible_value = _visible_value(np.concatenate(flags)) if flags else 1

    def __len__(self) -> int:
        return len(self.index)

    @property
    def subjects(self) -> list[int]:
        return sorted(self._subj)

    def labels(self, i: int) -> dict:
        """`ds[i]` without the images (nothing is read from disk): `subject`, `cover`, `frame`,
        `visible`, `joints_rgb`, `joints`, and `extras` where the subject has `synth.npz`."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"SLPDataset index {i} out of range ({len(self)} examples)")
        s, c, f = self.index[i]
        info = self._subj[s]
        j = info["joints"][:, :, f - 1]
        joints_rgb = j[:2].T - 1.0  # 1-based -> 0-based
        vis = (j[2] != 0) if self.visible_value else (j[2] == 0)
        out = dict(subject=s, cover=c, frame=f, visible=vis.astype(np.float32), joints_rgb=joints_rgb,
                   joints=apply_homography(info["rgb2depth"], joints_rgb).astype(np.float32))
        if info["extras"] is not None:
            e = info["extras"]
            out["extras"] = {k: (v[f - 1] if v.ndim >= 1 and v.shape[0] == info["joints"].shape[2] and k not in
                                 PER_SUBJECT_EXTRAS else v) for k, v in e.items()}
        return out

    def __getitem__(self, i: int) -> dict:
        out = self.labels(i)
        s, c, f = self.index[i]
        info = self._subj[s]
        d = info["dir"]
        if "depth" in self.modalities:
            raw = load_npy(d / "depthRaw" / c / f"{f:06d}.npy", "depth image")
            if raw.ndim != 2:
                raise ValueError(f"SLP: depth image {d / 'depthRaw' / c / f'{f:06d}.npy'} must be 2-D, got {raw.shape}")
            out["depth"] = raw.astype(np.float32) / 1000.0
        if "rgb" in self.modalities:
            p = d / "RGB" / c / f"image_{f:06d}.png"
            if not p.is_file():
                raise FileNotFoundError(f"SLP: missing RGB image: {p}")
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"SLP: cannot decode RGB image {p}")
            size = out["depth"].shape[::-1] if "depth" in out else DEPTH_SIZE
            out["rgb"] = cv2.warpPerspective(img[..., ::-1], info["rgb2depth"], tuple(int(x) for x in size),
                                             flags=cv2.INTER_LINEAR)
        return out

    def batches(self, batch_size: int, key: jax.Array, size: int = 256, shuffle: bool = True,
                augment: Callable[[jax.Array, dict], dict] | None = None, padding: float = 1.2,
                drop_last: bool = True) -> Iterator[dict]:
        """Batches of square crops around the joints, resized to `size`.

        Yields dicts of numpy arrays: `depth [B, S, S, 1]` metres, `rgb [B, S, S, 3]`
        float32 in [0, 1], `joints [B, K, 2]` (crop px), `visible [B, K]`,
        `box [B, 3]` (x0, y0, side in depth-frame px), `subject`, `frame`, `cover [B]`
        (index into COVERS). `augment(key, example) -> example` runs per example
        after cropping with its own key (`fold_in(key, position)`).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n = len(self)
        order = np.asarray(jax.random.permutation(key, n)) if shuffle else np.arange(n)
        stop = n - n % batch_size if drop_last else n
        for b0 in range(0, stop, batch_size):
            exs = []
            for pos in range(b0, min(b0 + batch_size, n)):
                ex = crop_example(self[int(order[pos])], size, padding)
                if augment is not None:
                    ex = augment(jax.random.fold_in(key, pos), ex)
                exs.append(ex)
            yield {k: np.stack([e[k] for e in exs]) for k in exs[0]}


def crop_example(ex: dict, size: int, padding: float = 1.2, context: float = 1.0) -> dict:
    """A square crop of an `SLPDataset` example around its joints, resized to `size`.

    The box `(x0, y0, side)` is in image px with pixel centres at integers: the box edge
    `x0` maps to crop px `-0.5`, and a point `x` to
    `(x - x0) * size / side - 0.5`. `models.heatmap_to_image` inverts it (`geometry.camera`).
    `box` is the nominal crop (`padding` x the joints' longest side, at least 16 px); with
    `context > 1` the image is cropped `context` x larger around the same centre (the
    training crops' jitter draws from it) and `joints` are in that crop's px. A `height`
    entry (metres above the table) is cropped like the depth."""
    xy = ex["joints"]
    lo, hi = xy.min(0), xy.max(0)
    side = float(max(padding * np.max(hi - lo), 16.0))
    c = (lo + hi) / 2
    x0, y0 = c[0] - side / 2, c[1] - side / 2
    cs = side * context
    # pixel centres at integers: the box edge x0 (image px) maps to the crop edge -0.5 (geometry.camera)
    A = box_affine((c[0] - cs / 2, c[1] - cs / 2, cs), size)
    out = dict(joints=(xy @ A[:, :2].T + A[:, 2]).astype(np.float32), visible=ex["visible"],
               box=np.array([x0, y0, side], np.float32), subject=np.int32(ex["subject"]), frame=np.int32(ex["frame"]),
               cover=np.int32(COVERS.index(ex["cover"])))
    for k in ("depth", "height"):
        if k in ex:
            out[k] = cv2.warpAffine(ex[k], A, (size, size), flags=cv2.INTER_NEAREST)[..., None]
    if "rgb" in ex:
        out["rgb"] = cv2.warpAffine(ex["rgb"], A, (size, size), flags=cv2.INTER_LINEAR).astype(np.float32) / 255.0
    return out


class DepthFolder:
    """Unlabeled depth images under `root` (recursively): 16-bit PNG in millimetres, or
    `.npy` in millimetres or metres (`units="auto"`: float arrays whose largest value
    is below 20 are metres, everything else millimetres). `ds[i]` -> `[H, W]` float32
    metres (0 = missing)."""

    def __init__(self, root, units: str = "auto"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"depth folder not found: {self.root}")
        if units not in ("auto", "mm", "m"):
            raise ValueError(f"units must be 'auto', 'mm' or 'm', got {units!r}")
        self.units = units
        self.files = sorted(p for p in self.root.rglob("*") if p.suffix.lower() in (".png", ".npy"))
        if not self.files:
            raise FileNotFoundError(f"no .png or .npy depth images under {self.root}")

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> np.ndarray:
        p = self.files[i]
        if p.suffix.lower() == ".png":
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if a is None:
                raise ValueError(f"cannot decode depth PNG {p}")
            if a.dtype != np.uint16 or a.ndim != 2:
                raise ValueError(f"depth PNG {p} must be single-channel 16-bit (mm), got {a.dtype} {a.shape}")
            metres = False
        else:
            a = load_npy(p, "depth image")
            if a.ndim != 2:
                raise ValueError(f"depth image {p} must be 2-D [H, W], got {a.shape}")
            if self.units == "auto":
                metres = np.issubdtype(a.dtype, np.floating) and float(np.nanmax(a, initial=0)) < 20
            else:
                metres = self.units == "m"
        a = np.nan_to_num(a.astype(np.float32), nan=0.0)
        return a if metres else a / 1000.0


def joint_depths(depth: np.ndarray, joints: np.ndarray, window: int = 7) -> np.ndarray:
    """The depth (metres) under each joint: `depth [H, W]` (0 = missing), `joints [K, 2]`
    (px) -> `[K]`, the median of the valid pixels in a `window` x `window` square around the
    rounded joint (clipped to the frame); 0 where no pixel of it is valid."""
    depth, joints = np.asarray(depth), np.asarray(joints)
    if depth.ndim != 2 or joints.ndim != 2 or joints.shape[-1] != 2:
        raise ValueError(f"joint_depths: expected depth [H, W] and joints [K, 2], got {depth.shape}, {joints.shape}")
    H, W = depth.shape
    r = window // 2
    out = np.zeros(len(joints), np.float32)
    for k, (x, y) in enumerate(np.round(joints).astype(np.int64)):
        patch = depth[max(y - r, 0):max(min(y + r + 1, H), 0), max(x - r, 0):max(min(x + r + 1, W), 0)]
        valid = patch[patch > 0]
        if valid.size:
            out[k] = np.median(valid)
    return out
