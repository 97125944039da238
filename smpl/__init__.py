"""A differentiable, jitted SMPL body model in JAX.

    import jax, smpl
    model = smpl.load("open")                        # shipped open model, or an SMPL .pkl/.npz
    out = jax.jit(smpl.forward)(model, betas, pose)  # [..., 10], [..., 24, 3]
    out.vertices, out.joints, out.transforms

Names and semantics follow smplx.
"""

from smpl import rotations
from smpl.lbs import Output, forward, joints, joints_and_keypoints, keypoint_names, keypoints, pose_to_matrices, rest_joints
from smpl.mesh import save_mesh, to_trimesh
from smpl.model import (OPEN_MODEL_PATH, SLP_KEYPOINT_NAMES, SMPL_HEAD_TOP_VERTEX, SMPL_JOINT_NAMES,
                        SMPL_PARENTS, BodyModel, default_keypoints, load, save_npz, save_pkl)

__all__ = [
    "BodyModel", "OPEN_MODEL_PATH", "Output", "SLP_KEYPOINT_NAMES", "SMPL_HEAD_TOP_VERTEX", "SMPL_JOINT_NAMES",
    "SMPL_PARENTS", "default_keypoints", "forward", "joints", "joints_and_keypoints", "keypoint_names", "keypoints", "load",
    "pose_to_matrices", "rest_joints", "rotations", "save_mesh", "save_npz", "save_pkl",
    "to_trimesh",
]
