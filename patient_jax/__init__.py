"""patient-jax: self-supervised 3D patient modeling with multi-modal attentive
fusion (Zheng et al., MICCAI 2022), reimplemented and extended in JAX/Flax.

    import patient_jax
    params = patient_jax.load_pretrained()          # shipped weights, trained on synthetic data only
    pred = patient_jax.predict(params, rgbd)        # rgbd [H, W, 4]: RGB + depth (m) of the depth frame

The body model lives in the top-level package `smpl`; synthetic data in
`data_synth`. The sub-packages, in the order their imports point (README, "Layout"):
app -> clinical -> evaluate -> infer (train beside it) -> models -> data -> geometry.
"""

__version__ = "0.1.0"

__all__ = ["Prediction", "PredictParams", "load_pretrained", "predict", "refine", "RefineConfig", "__version__"]


def __getattr__(name):
    # lazily, to keep `import patient_jax` light: it must not import JAX's backend
    # (jax.distributed.initialize has to run before anything touches it, see patient_jax.train)
    if name in ("Prediction", "PredictParams", "load_pretrained", "predict", "refine", "RefineConfig"):
        from patient_jax import infer

        return getattr(infer, name)
    raise AttributeError(f"module 'patient_jax' has no attribute {name!r}")
