"""patient-jax: self-supervised 3D patient modeling with multi-modal attentive
fusion (Zheng et al., MICCAI 2022), reimplemented and extended in JAX/Flax.

    import patient_jax
    params = patient_jax.load_pretrained()          # shipped weights, trained on synthetic data only
    pred = patient_jax.predict(params, rgbd)        # rgbd [H, W, 4]: RGB + depth (m) of the depth frame

The body model lives in the top-level package `smpl`; synthetic data in
`data_synth`. The sub-packages, in the order their imports point (README, "Layout"):
app -> clinical -> evaluate -> infer (train beside it) -> models -> data -> geometry.
"""

from patient_jax.version import __version__

__all__ = ["Prediction", "PredictParams", "load_pretrained", "predict", "refine", "RefineConfig", "load_exported",
           "enable_compilation_cache", "__version__"]


def __getattr__(name):
    # lazily, to keep `import patient_jax` light: it must not import JAX's backend
    # (jax.distributed.initialize has to run before anything touches it, see patient_jax.train)
    if name in ("Prediction", "PredictParams", "load_pretrained", "predict", "refine", "RefineConfig"):
        from patient_jax import infer

        return getattr(infer, name)
    if name == "load_exported":  # an exported predict runs without the model code (patient_jax.exported)
        from patient_jax.exported import load_exported

        return load_exported
    if name == "enable_compilation_cache":  # the persistent XLA cache (patient_jax.xla)
        from patient_jax.xla import enable_compilation_cache

        return enable_compilation_cache
    raise AttributeError(f"module 'patient_jax' has no attribute {name!r}")
