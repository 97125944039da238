"""Evaluation: keypoint tables and the fusion rule (`evaluate.keypoints`), true meshes and
mesh errors (`evaluate.meshes`), full-frame predictions against the truth
(`evaluate.frames`), reports (`evaluate.report`) and the paper's tables from the trained runs
(`evaluate.paper`). The per-example metrics themselves are `patient_jax.metrics`."""
