"""Synthetic data for patient-jax.

- `data_synth.poses`: lying patient poses (sampler with joint limits) and
  pose-bank loaders (AMASS, STRAPS-style).
- `data_synth.pairs`: on-the-fly (heatmaps -> SMPL pose and shape) training
  pairs for the mesh regressor: `PairConfig`, `sample_pair`, `sample_pairs`,
  `PairStream`, `clean_heatmaps`.
- `data_synth.render`: a z-buffer triangle rasterizer in JAX.
- `data_synth.scene`: SLP-like RGB-D patient scenes (mattress, pillow, covers,
  sensor model); `data_synth.slp`: the SLP-layout writer; `data_synth.slp_layout`: the
  layout's conventions (covers, keypoint names, the depth camera, splits, paths), which
  `patient_jax.data.readers` reads by.
- `data_synth.support`: how the scenes' patients rest on the mattress (the trunk's
  support gap per lying class).
"""

from data_synth import poses, render, scene
from data_synth.pairs import (FLIP_PAIRS, PairConfig, PairStream, clean_heatmaps, draw_heatmaps, project, sample_pair,
                              sample_pairs)

__all__ = ["FLIP_PAIRS", "PairConfig", "PairStream", "clean_heatmaps", "draw_heatmaps", "poses", "project", "render",
           "scene", "sample_pair", "sample_pairs"]
