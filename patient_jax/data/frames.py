"""Input frames for `predict` from files and SLP-layout folders.

Letters: N frames, H x W the depth frame, K = 14 keypoints.

- `read_rgbd(rgb, depth, intrinsics=None)`: an RGB image (any format OpenCV reads,
  registered to the depth frame, the same H x W) and a depth map (`.npy` in metres or
  millimetres, or a 16-bit `.png` in millimetres, SLP's) -> `rgbd [H, W, 4]` float32 and
  `K [3, 3]` (a `.npy`, or a text file of 9 numbers; default SLP's depth camera).
- `slp_rgbd(root, subject, frame, cover, lab)`: one frame of an SLP-layout folder (real
  SLP or `patient-jax synth-slp`) -> `(rgbd, K, example)`.
- `load_frames(root, lab, subjects)`: every frame of those subjects as rows (`rgbd`, `K`,
  `joints`, `cover`, ...; with `synth.npz`, the ground truth in the depth camera's frame),
  and `stack_rows(rows, key)`; `split_frames(root, lab, split, what)` the same, checked to hold
  frames of that split's subjects only (a training task's data and validation folders).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from data_synth.slp_layout import COVERS, DEPTH_K, SURFACES, frame_truth, split_subjects, surface_path
from patient_jax.data.readers import SLPDataset

__all__ = ["read_rgbd", "read_depth", "read_intrinsics", "slp_rgbd", "example_rgbd", "load_frames", "stack_rows",
           "read_surface", "label_row", "example_K", "split_frames"]


def read_depth(path) -> np.ndarray:
    """`[H, W]` float32 metres (0 = missing) from a `.npy` (float arrays whose largest value is
    below 20 are metres, anything else millimetres) or a 16-bit `.png` (millimetres)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"depth file not found: {p}")
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"cannot read depth {p}: {e}") from None
        is_float = np.issubdtype(d.dtype, np.floating)
        if d.ndim == 3 and d.shape[-1] == 1:
            d = d[..., 0]
        if d.ndim != 2:
            raise ValueError(f"depth {p}: expected [H, W], got shape {d.shape}")
        d = d.astype(np.float32)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"depth {p} has non-finite values; mark missing depth with 0")
        return d if (is_float and d.max() < 20) else d / 1000.0
    if p.suffix.lower() == ".png":
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2 or d.dtype != np.uint16:
            raise ValueError(f"depth {p}: expected a single-channel 16-bit PNG in millimetres")
        return d.astype(np.float32) / 1000.0
    raise ValueError(f"depth {p}: expected a .npy or a 16-bit .png, got {p.suffix!r}")


def read_surface(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """`[H, W]` uint8 surface labels (indices into `SURFACES`) from a `write_slp` PNG; `shape`
    `(H, W)`, if given, must match."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"surface labels not found: {p}")
    s = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if s is None or s.ndim != 2 or s.dtype != np.uint8:
        raise ValueError(f"surface labels {p}: expected a single-channel 8-bit PNG")
    if shape is not None and s.shape != tuple(shape):
        raise ValueError(f"surface labels {p} are {s.shape[1]} x {s.shape[0]} px, the depth {shape[1]} x {shape[0]}")
    if s.max() >= len(SURFACES):
        raise ValueError(f"surface labels {p}: values must be < {len(SURFACES)} ({', '.join(SURFACES)}), got {s.max()}")
    return s


def read_intrinsics(path) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {p}")
    try:
        K = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read intrinsics {p}: {e}") from None
    K = np.asarray(K, np.float32)
    if K.size != 9:
        raise ValueError(f"intrinsics {p}: expected a 3 x 3 matrix, got shape {K.shape}")
    return K.reshape(3, 3)


def read_rgbd(rgb, depth, intrinsics=None) -> tuple[np.ndarray, np.ndarray]:
    d = read_depth(depth)
    p = Path(rgb)
    if not p.is_file():
        raise FileNotFoundError(f"RGB image not found: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read the RGB image {p}")
    if img.shape[:2] != d.shape:
        raise ValueError(f"the RGB image {p} is {img.shape[1]} x {img.shape[0]} px but the depth is "
                         f"{d.shape[1]} x {d.shape[0]}: predict needs RGB registered to the depth frame "
                         f"(SLPDataset warps SLP's RGB with its homography)")
    # into one preallocated array (a reversed-stride astype and a concatenate cost 3x the PNG decode)
    out = np.empty(d.shape + (4,), np.float32)
    np.divide(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.float32(255.0), out=out[..., :3], casting="unsafe")
    out[..., 3] = d
    K = DEPTH_K.copy() if intrinsics is None else read_intrinsics(intrinsics)
    return out, K


def slp_rgbd(root, subject: int, frame: int, cover: str = "uncover", lab: str = "danaLab"):
    """`(rgbd [H, W, 4], K [3, 3], example)` of one SLP-layout frame (1-based frame number)."""
    ds = SLPDataset(root, split="all", covers=(cover,), lab=lab, subjects=[int(subject)])
    hits = [i for i, (_, _, f) in enumerate(ds.index) if int(f) == int(frame)]
    if not hits:
        raise FileNotFoundError(f"SLP: no frame {frame} of {lab} subject {subject} ({cover}) under {root}; "
                                f"it has frames {sorted({int(f) for _, _, f in ds.index})}")
    ex = ds[hits[0]]
    return (*example_rgbd(ex), ex)


def example_K(ex: dict) -> np.ndarray:
    """An `SLPDataset` example's depth camera `K [3, 3]`: `synth.npz`'s, else SLP's."""
    ext = ex.get("extras") or {}
    return np.asarray(ext["depth_K"], np.float32) if "depth_K" in ext else DEPTH_K.copy()


def example_rgbd(ex: dict) -> tuple[np.ndarray, np.ndarray]:
    """An `SLPDataset` example -> `(rgbd [H, W, 4], K [3, 3])` (`synth.npz`'s K, else SLP's)."""
    rgbd = np.concatenate([ex["rgb"].astype(np.float32) / 255.0, ex["depth"][..., None]], -1)
    return rgbd, example_K(ex)


def load_frames(root, lab: str = "danaLab", subjects=None) -> list[dict]:
    """Every frame of `subjects` (default all) under `root/lab`, each a dict: `rgbd [H, W, 4]`,
    `K [3, 3]`, `joints [K, 2]` (depth-frame px), `cover` (index into COVERS), `subject`,
    `frame`; with `synth.npz` also the truth (`data_synth.slp_layout.frame_truth`):
    `keypoints3d [K, 3]` (camera frame), `betas`, `pose`, `transl`, `depth_R`, `depth_t`; where
    the frame has surface labels (`write_slp`'s `surface/`), `surface [H, W]` uint8."""
    ds = SLPDataset(root, split="all", lab=lab, subjects=subjects)
    rows = []
    for i in range(len(ds)):
        e = ds[i]
        rgbd, K = example_rgbd(e)
        row = {"rgbd": rgbd, "K": K, **label_row(e)}
        sp = surface_path(root, lab, e["subject"], e["cover"], e["frame"])
        if sp.is_file():
            row["surface"] = read_surface(sp, rgbd.shape[:2])
        rows.append(row)
    return rows


def split_frames(root, lab: str, split: str, what: str) -> list[dict]:
    """`load_frames(root, lab)`, checked: at least one frame (else FileNotFoundError), and for
    danaLab only subjects of `split` (`data_synth.slp_layout.split_subjects`; else ValueError).
    `what` names the folder in the messages (a task's config field: "facing task data_root")."""
    try:
        rows = load_frames(root, lab)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{what}: {e}") from None
    if not rows:
        raise FileNotFoundError(f"{what}: no {lab} frames under {root}")
    if lab == "danaLab":
        bad = sorted({r["subject"] for r in rows} - set(split_subjects("danaLab", split)))
        if bad:
            raise ValueError(f"{what} {root} holds {lab} subjects {bad[:5]} outside the {split} split")
    return rows


def label_row(ex: dict) -> dict:
    """An `SLPDataset` example (or its `labels(i)`) -> `load_frames`' row without the images:
    `joints`, `cover` (index), `subject`, `frame`, and the 3D truth where `synth.npz` has it."""
    row = {"joints": ex["joints"], "cover": COVERS.index(ex["cover"]), "subject": ex["subject"], "frame": ex["frame"]}
    ext = ex.get("extras") or {}
    if "keypoints3d" in ext:
        t = frame_truth(ext, None)
        row.update(keypoints3d=t["keypoints3d"], betas=t["betas"], pose=t["pose"], transl=t["transl"],
                   depth_R=t["R"], depth_t=t["t"])
    return row


def stack_rows(rows: list[dict], key: str) -> np.ndarray:
    """`[N, ...]`: the rows' `key`, stacked."""
    return np.stack([r[key] for r in rows])
