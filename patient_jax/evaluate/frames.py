"""Full-frame `predict` output against the frames' ground truth (the quickstart's tables).

Letters: N frames, K = 14 keypoints.
"""

from __future__ import annotations

import numpy as np

from patient_jax.data.frames import stack_rows
from patient_jax.evaluate.meshes import mesh_errors
from patient_jax.metrics import keypoint_errors, per_cover

__all__ = ["evaluate_predictions", "MESH_COLUMNS"]

# evaluate_predictions' names for mesh_errors' figures
MESH_COLUMNS = {"pa_mpjpe": "PA-MPJPE mm", "mpjpe": "MPJPE mm (hips aligned)",
                "abs_mpjpe": "placed MPJPE mm (camera frame)", "pve_t_sc": "PVE-T-SC mm"}


def evaluate_predictions(pred, rows, body) -> dict:
    """Per cover ("all", "uncover", ...): 2D MPJPE px and PCK@0.3 % of RGB, D and RGBD (over all
    14 joints, and `pck03_12_%` over the paper's Table 4 subset, the 12 limb joints); the
    mesh's PA-MPJPE, pelvis-aligned MPJPE and absolute (camera-frame) MPJPE in mm, and PVE-T-SC
    (mm) when the rows carry 3D truth (`evaluate.meshes.mesh_errors`); the mean fusion score."""
    gt = stack_rows(rows, "joints")
    per = {}
    for name, kp in (("RGB", pred.keypoints_rgb), ("D", pred.keypoints_depth), ("RGBD", pred.keypoints)):
        e = keypoint_errors(kp, gt)
        per[f"{name} mpjpe_px"], per[f"{name} pck03_%"] = e["mpjpe_px"], 100 * e["pck03"]
        per[f"{name} pck03_12_%"] = 100 * e["pck03_limbs"]  # the paper's Table 4 joints
    if all("keypoints3d" in r for r in rows):
        truth = {"keypoints3d": stack_rows(rows, "keypoints3d"), "betas": stack_rows(rows, "betas")}
        me = mesh_errors(pred.keypoints3d, pred.betas, truth, body)
        per.update({MESH_COLUMNS[k]: me[k] for k in MESH_COLUMNS})
    per["score"] = np.asarray(pred.score)
    return per_cover(per, np.array([r["cover"] for r in rows]))
