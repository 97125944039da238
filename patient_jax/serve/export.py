"""`patient-jax export`: `predict` with its weights serialised by `jax.export` (StableHLO) into
one file that `patient_jax.load_exported` runs without the model code (`patient_jax.exported`).

Letters: B the exported batch, H x W the depth frame.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from jax import export

from data_synth.slp_layout import DEPTH_SIZE
from patient_jax.exported import ExportedPredict, load_exported, write_exported
from patient_jax.infer.bundles import PRETRAINED, load_pretrained
from patient_jax.infer.pipeline import predict_core
from patient_jax.infer.types import Prediction, PredictParams
from patient_jax.version import __version__
from patient_jax.xla import compiler_options, default_cache_dir

__all__ = ["export_predict", "OUTPUTS", "cached_predict"]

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
            "outputs": list(OUTPUTS), "config": repr(params.config), "body_model": params.config.body_model,
            "compiler_options": {b: compiler_options(b) for b in platforms if compiler_options(b)},
            "note": "trained on synthetic data only; not validated on patients; not a medical device",
            "export_s": round(time.perf_counter() - t0, 1)}
    path = write_exported(Path(out), blob, meta)
    meta["bytes"] = path.stat().st_size
    return meta



def cached_predict(weights, size: tuple[int, int], batch: int = 1) -> ExportedPredict | None:
    """The warm start of the CLI's one-frame commands: `predict` with `weights` (a name or a
    bundle path) for `batch` frames of `size` `(H, W)`, exported once into the persistent
    compilation cache's folder (`exports/`, keyed by the weights file's bytes, the shapes, the
    backend and the versions) and loaded from there afterwards, so that a second run neither
    traces `predict` nor (XLA's cache) compiles it. None when the cache is off: no JAX cache
    folder, or `PATIENT_JAX_CACHE_DIR=off` (JAX's own folder, set elsewhere, then gets no exports)."""
    folder = jax.config.jax_compilation_cache_dir
    if not folder or default_cache_dir() is None:
        return None
    key = str(weights)
    src = PRETRAINED[key] if key in PRETRAINED else Path(weights)
    if not src.is_file():
        raise FileNotFoundError(f"no weights named {key!r}: choose one of {sorted(PRETRAINED)} or give a bundle path")
    h = hashlib.sha256(src.read_bytes())
    h.update(json.dumps([batch, list(size), jax.default_backend(), jax.__version__, __version__]).encode())
    path = Path(folder) / "exports" / f"predict-{h.hexdigest()[:24]}.jaxexport"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        export_predict(weights, tmp, batch, size)
        os.replace(tmp, path)  # whole or not at all: a killed run leaves no half file behind
    return load_exported(path)
