"""Inference: `predict` (`infer.pipeline`), its types and input checks (`infer.types`), the
networks of a config (`infer.networks`), bundles and the shipped weights (`infer.bundles`),
training runs read back as weights (`infer.runs`), the depth refinement `refine`
(`infer.fitting`) and fixed-size batching (`infer.batching`)."""

from patient_jax.infer.bundles import PRETRAINED, load_bundle, load_pretrained, save_bundle
from patient_jax.infer.fitting import RefineConfig, refine, refine_loss
from patient_jax.infer.networks import init_params
from patient_jax.infer.pipeline import find_patient, predict
from patient_jax.infer.types import PredictConfig, PredictParams, Prediction, check_input

__all__ = ["PRETRAINED", "PredictConfig", "PredictParams", "Prediction", "RefineConfig", "check_input",
           "find_patient", "init_params", "load_bundle", "load_pretrained", "predict", "refine",
           "refine_loss", "save_bundle"]
