"""`patient_jax.datasets`, the name the README documents: the SLP and depth-folder readers
(`patient_jax.data.readers`) and the SLP conventions (`data_synth.slp_layout`), re-exported.
An alias for users; nothing inside the package imports it."""

from data_synth.slp_layout import COVERS, DEPTH_FOCAL as SLP_DEPTH_FOCAL
from patient_jax.data.readers import DepthFolder, SLPDataset, crop_example, joint_depths
from patient_jax.geometry.camera import apply_homography

__all__ = ["COVERS", "SLP_DEPTH_FOCAL", "SLPDataset", "DepthFolder", "crop_example", "apply_homography", "joint_depths"]
