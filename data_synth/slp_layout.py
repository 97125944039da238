"""The SLP layout's conventions, defined once for its writer (`data_synth.slp`) and its
reader (`patient_jax.data.slp`), after smplx's small name tables.

Letters: M frames, K = 14 keypoints.

- `COVERS`: the cover conditions, in SLP's order (`cover` indices everywhere).
- `KEYPOINT_NAMES`: the 14 keypoints in SLP / LSP order (`smpl.SLP_KEYPOINT_NAMES`).
- `DEPTH_K`, `DEPTH_FOCAL`, `DEPTH_PRINCIPAL`, `DEPTH_SIZE`: SLP's depth camera (REFERENCE.md).
- `SPLITS`: the subjects of each lab's splits (danaLab: train 1-80, val 81-90, test 91-102),
  and `split_subjects(lab, split)`.
- `parse_subjects("1-30,91-102")`: subject ids from a command line's spec.
- `subject_dir`, `empty_depth_path`: where a subject's files and its empty-table frame are.
- `frame_truth(synth, frame)`: one frame's ground truth from a subject's `synth.npz`, in the
  depth camera's frame.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from smpl.model import SLP_KEYPOINT_NAMES

__all__ = ["COVERS", "KEYPOINT_NAMES", "DEPTH_K", "DEPTH_FOCAL", "DEPTH_PRINCIPAL", "DEPTH_SIZE", "SPLITS", "LABS",
           "split_subjects", "parse_subjects", "subject_dir", "empty_depth_path", "table_to_camera", "frame_truth", "PER_SUBJECT_EXTRAS",
           "SURFACES", "surface_path"]

COVERS = ("uncover", "cover1", "cover2")
KEYPOINT_NAMES = SLP_KEYPOINT_NAMES
LABS = ("danaLab", "simLab", "heldoutLab")
# SLP's depth camera: f = 367.8 px, principal point (208.1, 259.7); frames 424 x 512 (W x H)
DEPTH_FOCAL = 367.8
DEPTH_PRINCIPAL = (208.1, 259.7)
DEPTH_K = np.array([[DEPTH_FOCAL, 0.0, DEPTH_PRINCIPAL[0]], [0.0, DEPTH_FOCAL, DEPTH_PRINCIPAL[1]], [0.0, 0.0, 1.0]],
                   np.float32)
DEPTH_SIZE = (424, 512)  # (W, H)
# danaLab 1-80 train, 81-90 validation (every choice: checkpoints, thresholds, weights, early stops),
# 91-102 test (the final figures only); simLab and heldoutLab are test only
SPLITS = {("danaLab", "train"): range(1, 81), ("danaLab", "val"): range(81, 91), ("danaLab", "test"): range(91, 103),
          ("simLab", "test"): range(1, 8), ("heldoutLab", "test"): range(1, 8)}
# what each depth pixel sees (`surface/{cover}/{frame:06d}.png`, uint8 indices into SURFACES): the
# patient directly (skin, clothes, hair, a mask), a cover, or anything else (mattress, pillow, bed, room)
SURFACES = ("other", "body", "cover")
# synth.npz entries that are per subject, not per frame
PER_SUBJECT_EXTRAS = ("betas", "depth_K", "rgb_K", "depth_R", "depth_t", "rgb_R", "rgb_t", "table_pose_depth")


def split_subjects(lab: str, split: str) -> range:
    """The subject ids of `lab`'s `split` ("train", "val", "test"); a ValueError naming the splits."""
    if (lab, split) not in SPLITS:
        raise ValueError(f"split must be one of {sorted(s for lb, s in SPLITS if lb == lab)} (or 'all') for {lab}, "
                         f"got {split!r}")
    return SPLITS[(lab, split)]


def parse_subjects(spec: str) -> list[int]:
    """`--subjects`: a count `N` (ids 1..N), or ids and ranges like `91-102` or `1-30,91-102`."""
    spec = str(spec).strip()
    try:
        if re.fullmatch(r"\d+", spec):
            n = int(spec)
            if n < 1:
                raise ValueError
            return list(range(1, n + 1))
        ids = []
        for part in spec.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if not m:
                raise ValueError
            lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
            if lo < 1 or hi < lo:
                raise ValueError
            ids.extend(range(lo, hi + 1))
    except ValueError:
        raise ValueError(f"--subjects must be a count >= 1 or ids/ranges like '91-102' or '1-30,91-102', "
                         f"got {spec!r}") from None
    if len(set(ids)) != len(ids):
        raise ValueError(f"--subjects lists a subject twice: {spec!r}")
    return ids


def subject_dir(root, lab: str, subject: int) -> Path:
    """`{root}/{lab}/{subject:05d}`."""
    return Path(root) / lab / f"{int(subject):05d}"


def empty_depth_path(root, lab: str, subject: int) -> Path:
    """A rig's empty-table depth frame (`write_slp(..., empty=True)`), millimetres."""
    return subject_dir(root, lab, subject) / "depthRaw" / "empty" / f"{1:06d}.npy"


def surface_path(root, lab: str, subject: int, cover: str, frame: int) -> Path:
    """A frame's per-pixel surface labels (`SURFACES`; ours, written by `write_slp`): uint8 PNG."""
    return subject_dir(root, lab, subject) / "surface" / cover / f"{int(frame):06d}.png"


def table_to_camera(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Table-frame points `[..., 3]` -> the camera's frame, `R [3, 3]`, `t [3]` (table -> camera)."""
    return (np.asarray(points) @ np.asarray(R).T + np.asarray(t)).astype(np.float32)


def frame_truth(synth: dict, frame: int) -> dict:
    """One frame (1-based) of a subject's `synth.npz` arrays (or of `SLPDataset`'s per-frame
    `extras` with `frame=None`): `keypoints3d [K, 3]` in the depth camera's frame, `betas [S]`,
    `pose [24, 3]`, `transl [3]` (table frame), `R [3, 3]`, `t [3]` (table -> depth camera),
    `K [3, 3]`."""
    def per_frame(k):
        v = np.asarray(synth[k])
        return v if frame is None else v[int(frame) - 1]

    R, t = np.asarray(synth["depth_R"], np.float32), np.asarray(synth["depth_t"], np.float32)
    return {"keypoints3d": table_to_camera(per_frame("keypoints3d"), R, t),
            "betas": np.asarray(synth["betas"], np.float32), "pose": per_frame("pose").astype(np.float32),
            "transl": per_frame("transl").astype(np.float32), "R": R, "t": t,
            "K": np.asarray(synth["depth_K"], np.float32)}
