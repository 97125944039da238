"""patient-jax: self-supervised 3D patient modeling with multi-modal attentive
fusion (Zheng et al., MICCAI 2022), reimplemented and extended in JAX/Flax.

    import patient_jax
    params = patient_jax.load_pretrained()          # shipped weights, trained on synthetic data only
    pred = patient_jax.predict(params, rgbd)        # rgbd [H, W, 4]: RGB + depth (m) of the depth frame

The body model lives in the top-level package `smpl`; synthetic data in
`data_synth`.
"""

__version__ = "0.1.0"

from patient_jax.inference import Prediction, PredictParams, load_pretrained, predict  # noqa: E402

__all__ = ["Prediction", "PredictParams", "load_pretrained", "predict", "__version__"]
