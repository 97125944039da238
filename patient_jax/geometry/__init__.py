"""Geometry: the table's plane and calibration (`geometry.table`), camera frames and the
crops' pixel convention (`geometry.camera`). Below everything but `smpl` and `data_synth`."""

from patient_jax.geometry.camera import (apply_homography, box_affine, crop_frames, crop_K, input_to_heatmap,
                                         keypoint_box, to_crop)
from patient_jax.geometry.table import (TablePlane, load_calibration, mattress_plane, plane_in_camera,
                                        save_calibration, table_from_extrinsics, table_plane)

__all__ = ["TablePlane", "apply_homography", "box_affine", "crop_K", "crop_frames", "input_to_heatmap",
           "keypoint_box", "load_calibration", "mattress_plane", "plane_in_camera", "save_calibration",
           "table_from_extrinsics", "table_plane", "to_crop"]
