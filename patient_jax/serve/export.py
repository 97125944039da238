"""`patient-jax export`: `predict` with its weights serialised by `jax.export` (StableHLO) into
one file that `patient_jax.load_exported` runs without the model code (`patient_jax.exported`).

Letters: B the exported batch, H x W the depth frame.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from jax import export

from data_synth.slp_layout import DEPTH_SIZE
from patient_jax.exported import write_exported
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.pipeline import predict_core
from patient_jax.infer.types import Prediction, PredictParams
from patient_jax.version import __version__
from patient_jax.xla import compiler_options

__all__ = ["export_predict", "OUTPUTS"]

OUTPUTS = tuple(f.name for f in dataclasses.fields(Prediction))


def export_predict(weights, out, batch: int = 1, size: tuple[int, int] | None = None,
                   platforms: tuple[str, ...] | None = None) -> dict:
    """Export `predict(params, rgbd [B, H, W, 4], K [B, 3, 3])` with `weights` (a name or a bundle
    path, or `PredictParams`) baked in, for `batch` frames of `size` `(H, W)` (default SLP's
    depth frame) on `platforms` (default JAX's backend), to `out`. Returns the file's meta."""
    if int(batch) != batch or batch < 1:
        raise ValueError(f"export: batch must be a whole number >= 1, got {batch}")
    H, W = (DEPTH_SIZE[1], DEPTH_SIZE[0]) if size is None else (int(size[0]), int(size[1]))
    if min(H, W) < 32:
        raise ValueError(f"export: the frame must be at least 32 x 32 px, got {H} x {W}")
    params = weights if isinstance(weights, PredictParams) else load_pretrained(weights)
    platforms = tuple(platforms or (jax.default_backend(),))

    def fn(rgbd, K):  # the weights are constants of the exported function; the outputs in OUTPUTS' order
        p = predict_core(params, rgbd, K)
        return tuple(getattr(p, k) for k in OUTPUTS)

    opts = compiler_options(platforms[0]) if len(platforms) == 1 else None
    jitted = jax.jit(fn, compiler_options=opts) if opts else jax.jit(fn)
    specs = (jax.ShapeDtypeStruct((batch, H, W, 4), jnp.float32), jax.ShapeDtypeStruct((batch, 3, 3), jnp.float32))
    t0 = time.perf_counter()
    exp = export.export(jitted, platforms=platforms)(*specs)
    blob = exp.serialize()
    meta = {"version": __version__, "jax": jax.__version__, "platforms": list(platforms),
            "weights": str(weights) if not isinstance(weights, PredictParams) else "PredictParams",
            "inputs": {"rgbd": {"shape": [batch, H, W, 4], "dtype": "float32",
                                "what": "RGB registered to the depth frame in [0, 1] (or 0-255), depth in metres"},
                       "K": {"shape": [batch, 3, 3], "dtype": "float32", "what": "the depth camera's intrinsics"}},
            "outputs": list(OUTPUTS), "config": repr(params.config),
            "compiler_options": {b: compiler_options(b) for b in platforms if compiler_options(b)},
            "note": "trained on synthetic data only; not validated on patients; not a medical device",
            "export_s": round(time.perf_counter() - t0, 1)}
    path = write_exported(Path(out), blob, meta)
    meta["bytes"] = path.stat().st_size
    return meta

