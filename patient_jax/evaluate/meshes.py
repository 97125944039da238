"""The mesh evaluation: true meshes from the synthetic ground truth, and the mesh errors.

Letters: N frames, K = 14 keypoints, J = 24 joints, V vertices, S betas, h heatmap size.

- `true_meshes(rows, body)`: the scenes' true meshes in the depth camera's frame.
- `test_truth(data, lab, arrays, num_betas)`: the truth of cached test crops from each
  subject's `synth.npz`.
- `mesh_errors(keypoints3d, betas, truth, body)`: per frame, mm: the one definition of the
  MPJPE (hips aligned), PA-MPJPE, the absolute (camera-frame) MPJPE, PVE-T-SC and, with
  joints, the translation's error.
- `crop_heatmaps(keypoints, cfg)`: the regressor's input from image keypoints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import smpl
from data_synth.pairs import clean_heatmaps
from data_synth.slp_layout import frame_truth, subject_dir, table_to_camera
from patient_jax.metrics import mpjpe_3d, pa_mpjpe, pve_t_sc

__all__ = ["true_meshes", "test_truth", "mesh_errors", "crop_heatmaps"]


def true_meshes(rows, body: smpl.BodyModel) -> dict:
    """`rows` (`data.frames.load_frames`', with synth.npz's pose, transl, betas and cameras) ->
    `vertices [N, V, 3]`, `joints [N, J, 3]`, `keypoints3d [N, K, 3]` in the depth camera's
    frame, `betas [N, S]`, and the true table `R [N, 3, 3]`, `t [N, 3]` (table -> camera)."""
    need = ("pose", "transl", "betas", "depth_R", "depth_t")
    missing = sorted({k for r in rows for k in need if k not in r})
    if missing:
        raise ValueError(f"the frames lack the ground truth {missing} (synthetic synth.npz extras)")
    pose, transl, betas = (np.stack([r[k] for r in rows]) for k in ("pose", "transl", "betas"))
    R = np.stack([r["depth_R"] for r in rows]).astype(np.float32)
    t = np.stack([r["depth_t"] for r in rows]).astype(np.float32)
    o = smpl.forward(body, betas, pose, transl)
    kp = smpl.keypoints(body, o)

    def cam(x):
        return np.stack([table_to_camera(np.asarray(x[i]), R[i], t[i]) for i in range(len(R))])

    return {"vertices": cam(o.vertices), "joints": cam(o.joints), "keypoints3d": cam(kp), "betas": np.asarray(betas),
            "R": R, "t": t}


def test_truth(data: Path, lab: str, arrays: dict, num_betas: int) -> dict | None:
    """The cached test crops' bodies (`arrays["subject"]`, `["frame"]`) from each subject's
    `synth.npz`, in the depth camera's frame (`data_synth.slp_layout.frame_truth`):
    `keypoints3d [N, 14, 3]`, `betas [N, S]`, `pose [N, 24, 3]`, `transl [N, 3]`, `R [N, 3, 3]`,
    `t [N, 3]` (table -> depth camera), `K [N, 3, 3]`. None when a subject has no synth.npz
    (real SLP: no 3D labels)."""
    files = {}  # each subject's synth.npz, read once
    for subj in np.unique(arrays["subject"]):
        path = subject_dir(data, lab, int(subj)) / "synth.npz"
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            files[int(subj)] = {k: z[k] for k in ("keypoints3d", "betas", "pose", "transl", "depth_R", "depth_t",
                                                  "depth_K")}
    rows = []
    for subj, frame in zip(arrays["subject"], arrays["frame"]):
        r = frame_truth(files[int(subj)], int(frame))
        rows.append({**r, "betas": r["betas"][:num_betas]})
    return {k: np.stack([r[k] for r in rows]).astype(np.float32) for k in rows[0]} if rows else None


def mesh_errors(keypoints3d, betas, truth: dict, body: smpl.BodyModel, joints3d=None) -> dict:
    """Per frame, mm, of predicted `keypoints3d [N, K, 3]` and `betas [N, S']` against `truth`
    (`keypoints3d`, `betas`, and `joints [N, J, 3]` for the translation): `mpjpe` (the hips'
    midpoint aligned), `pa_mpjpe`, `abs_mpjpe` (no alignment: the placement, in the camera
    frame when both are), `pve_t_sc` (over the betas both have), and with `joints3d` the
    `transl_err` (the pelvis joint)."""
    kp, kt = np.asarray(keypoints3d), np.asarray(truth["keypoints3d"])
    S = min(np.shape(truth["betas"])[-1], np.shape(betas)[-1])
    out = {"mpjpe": 1000 * np.asarray(mpjpe_3d(kp, kt)),
           "pa_mpjpe": 1000 * np.asarray(pa_mpjpe(kp, kt)),
           "abs_mpjpe": 1000 * np.linalg.norm(kp - kt, axis=-1).mean(-1),
           "pve_t_sc": 1000 * np.asarray(pve_t_sc(body, np.asarray(betas)[:, :S], np.asarray(truth["betas"])[:, :S]))}
    if joints3d is not None:
        out["transl_err"] = 1000 * np.linalg.norm(np.asarray(joints3d)[:, 0] - truth["joints"][:, 0], axis=-1)
    return out


def crop_heatmaps(keypoints: np.ndarray, cfg, visible: np.ndarray | None = None,
                  amplitude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The mesh regressor's input from image keypoints `[N, K, 2]` (px): the pairs' square crop
    around them (`cfg.crop_padding` x the longest side of their box, centred, no jitter) and
    heatmaps of width `cfg.sigma` there (`data_synth.clean_heatmaps`), as the regressor's
    held-out pairs are drawn; each Gaussian's peak is `amplitude [N, K]` (in (0, 1]; what
    `predict` draws from the detectors' confidence, `data_synth.confidence_amplitude`), else 1.
    `cfg` is a `data_synth.PairConfig`. Returns `heatmaps [N, h, h, K]` and `box [N, 3]` (x0, y0, side)."""
    kp = np.asarray(keypoints, np.float32)
    if kp.ndim != 3 or kp.shape[-1] != 2:
        raise ValueError(f"crop_heatmaps: expected keypoints [N, K, 2], got {kp.shape}")
    if amplitude is not None:
        amplitude = np.asarray(amplitude, np.float32)
        if amplitude.shape != kp.shape[:2]:
            raise ValueError(f"crop_heatmaps: expected amplitude [N, K] = {kp.shape[:2]}, got {amplitude.shape}")
        if not np.all((amplitude > 0) & (amplitude <= 1)):
            raise ValueError("crop_heatmaps: amplitudes must be in (0, 1] (NaN included in what is refused)")
    lo, hi = kp.min(1), kp.max(1)
    side = cfg.crop_padding * np.max(hi - lo, -1)
    x0 = (lo + hi) / 2 - side[:, None] / 2
    h = cfg.heatmap_size
    kp2d = (kp - x0[:, None]) * (h / side)[:, None, None] - 0.5  # the pairs' pixel-centre convention
    vis = np.all((kp2d >= -0.5) & (kp2d < h - 0.5), -1).astype(np.float32)
    if visible is not None:
        vis = vis * np.asarray(visible, np.float32)
    hm = np.asarray(clean_heatmaps({"keypoints2d": kp2d, "visible": vis}, cfg))
    if amplitude is not None:  # draw_heatmaps scales each Gaussian by its amplitude
        hm = hm * amplitude[:, None, None, :]
    return hm, np.concatenate([x0, side[:, None]], -1)
