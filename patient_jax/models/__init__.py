"""The networks: HRNet, ResNet / SimpleBaseline, SimSiam, attentive RGB-D fusion,
the mesh regressor, heatmap decoding and weight transfer; one factory per family
(`hrnet(arch)`, `regressor(arch)`).

Every model is a Flax Linen module with a pure `apply` returning
`(output, aux)`; `dtype` is the compute dtype (e.g. `jnp.bfloat16`),
parameters stay float32. Jit them with `patient_jax.xla.jit` for the CPU
compiler settings the benchmarks use.
"""

from patient_jax.models.decoding import decode_heatmaps, decode_keypoints, decode_to_frame, gaussian_blur, heatmap_to_image, peak_mass
from patient_jax.models.facing import FacingNet, FacingNetSmall, FacingNetTiny, facing_loss
from patient_jax.models.fusion import (Attention, AttentiveFusion, AttentiveFusionTiny, RGBDKeypointNet,
                                       fusion_labels, fusion_loss)
from patient_jax.models.pose_hrnet import HRNET_ARCHS, HRNet, HRNetTiny, HRNetW18, HRNetW18Small, HRNetW32, HRNetW48, hrnet
from patient_jax.models.layers import BatchNorm, Conv, conv2d
from patient_jax.models.mesh_regressor import (REGRESSOR_ARCHS, MeshRegressor, MeshRegressorSmall, MeshRegressorTiny,
                                          default_init_pose, regressor, weak_perspective_to_translation)
from patient_jax.models.resnet import PoseResNet, ResNet, ResNet18, ResNet34, ResNet50, ResNetTiny
from patient_jax.data.augment import DepthAugConfig, augment_depth, augment_depth_batch  # SimSiam's views
from patient_jax.models.simsiam import SimSiam, simsiam_loss
from patient_jax.models.surface import NUM_SURFACES, SurfaceNet, SurfaceNetSmall, SurfaceNetTiny, surface_loss
from patient_jax.models.transfer import TransferReport, flatten_variables, transfer_params

__all__ = [
    "Attention", "AttentiveFusion", "FacingNet", "FacingNetSmall", "FacingNetTiny", "facing_loss", "AttentiveFusionTiny", "BatchNorm", "Conv", "DepthAugConfig", "HRNet",
    "HRNetTiny", "HRNetW18", "HRNetW18Small", "HRNET_ARCHS", "hrnet", "HRNetW32", "HRNetW48", "MeshRegressor",
    "MeshRegressorSmall", "MeshRegressorTiny", "PoseResNet", "REGRESSOR_ARCHS", "regressor",
    "RGBDKeypointNet", "NUM_SURFACES", "SurfaceNet", "SurfaceNetSmall", "SurfaceNetTiny", "surface_loss", "ResNet", "ResNet18", "ResNet34", "ResNet50", "ResNetTiny", "SimSiam", "TransferReport",
    "augment_depth", "augment_depth_batch", "conv2d", "decode_heatmaps", "decode_keypoints", "decode_to_frame", "default_init_pose", "flatten_variables",
    "fusion_labels", "fusion_loss", "gaussian_blur", "heatmap_to_image", "peak_mass", "simsiam_loss", "transfer_params",
    "weak_perspective_to_translation",
]
