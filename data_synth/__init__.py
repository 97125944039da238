"""Synthetic data for patient-jax.

- `data_synth.poses`: lying patient poses (sampler with joint limits) and
  pose-bank loaders (AMASS, STRAPS-style).
- `data_synth.pairs`: on-the-fly (heatmaps -> SMPL pose and shape) training
  pairs for the mesh regressor: `PairConfig`, `sample_pair`, `sample_pairs`,
  `PairStream`.
"""

from data_synth import poses
from data_synth.pairs import FLIP_PAIRS, PairConfig, PairStream, draw_heatmaps, project, sample_pair, sample_pairs

__all__ = ["FLIP_PAIRS", "PairConfig", "PairStream", "draw_heatmaps", "poses", "project", "sample_pair",
           "sample_pairs"]
