"""Synthetic data for patient-jax: training pairs for the mesh regressor and
RGB-D patient scenes in the SLP layout (built up by later work items)."""
