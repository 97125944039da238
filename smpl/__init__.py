"""A differentiable, jitted SMPL body model in JAX.

    import jax, smpl
    model = smpl.load("SMPL_NEUTRAL.pkl")          # or .npz
    out = jax.jit(smpl.forward)(model, betas, pose)  # [..., 10], [..., 24, 3]
    out.vertices, out.joints, out.transforms

Names and semantics follow smplx.
"""

from smpl import rotations
from smpl.lbs import Output, forward, joints, pose_to_matrices, rest_joints
from smpl.mesh import save_mesh, to_trimesh
from smpl.model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel, load, save_npz, save_pkl

__all__ = [
    "BodyModel", "Output", "SMPL_JOINT_NAMES", "SMPL_PARENTS", "forward", "joints", "load",
    "pose_to_matrices", "rest_joints", "rotations", "save_mesh", "save_npz", "save_pkl",
    "to_trimesh",
]
