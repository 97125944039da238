"""patient-jax: self-supervised 3D patient modeling with multi-modal attentive
fusion (Zheng et al., MICCAI 2022), reimplemented and extended in JAX/Flax.

The body model lives in the top-level package `smpl`; synthetic data in
`data_synth`.
"""

__version__ = "0.1.0"
