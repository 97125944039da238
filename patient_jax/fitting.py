"""`patient_jax.fitting`, the name earlier READMEs used: the depth refinement
(`patient_jax.infer.fitting`: `refine`, `RefineConfig`, ...), re-exported. An alias for users;
nothing inside the package imports it."""

from patient_jax.infer.fitting import (TERMS, RefineConfig, euler_from_matrix, free_space, nearest_depth, refine,
                                      refine_loss)

__all__ = ["TERMS", "RefineConfig", "euler_from_matrix", "free_space", "nearest_depth", "refine", "refine_loss"]
