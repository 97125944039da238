"""An exported `predict`: the jitted function serialised with `jax.export` (StableHLO, the
weights inside), run without patient-jax's model code.

    patient-jax export --weights synthetic-small --batch 4 --out predict.jaxexport
    run = patient_jax.load_exported("predict.jaxexport")
    out = run(rgbd, K)        # rgbd [B, H, W, 4], K [B, 3, 3] -> {"keypoints": [B, 14, 2], ...}

Letters: B the exported batch, H x W the exported depth frame.

The file (`.jaxexport`) is a numpy `.npz` read with `allow_pickle=False`: `exported` (the
bytes of `jax.export.Exported.serialize()`) and `meta` (UTF-8 JSON: the format, the package
version, the input shapes and dtypes, the output names, the weights' name and how it was
made). This module imports only jax and numpy: the exported call does not build or import the
Flax modules (`patient_jax.models`). The call refuses inputs whose shapes or dtypes differ from
the exported ones, with a `ValueError` naming both.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["FORMAT", "ExportedPredict", "load_exported", "write_exported", "read_exported_meta"]

FORMAT = "patient-jax-export-1"


def write_exported(path, serialized: bytes, meta: dict) -> Path:
    """Write `serialized` (`Exported.serialize()`) and `meta` to `path` (the format above)."""
    path = Path(path)
    meta = {"format": FORMAT, **meta}
    with open(path, "wb") as f:
        np.savez(f, exported=np.frombuffer(bytes(serialized), np.uint8),
                 meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    return path


def _read(path: Path) -> tuple[bytes, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"exported predict not found: {path} (patient-jax export writes one)")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not {"exported", "meta"} <= set(z.files):
                raise ValueError(f"keys {sorted(z.files)}, expected 'exported' and 'meta'")
            blob, meta = z["exported"], json.loads(z["meta"].tobytes().decode())
    except (OSError, ValueError, zipfile.BadZipFile, UnicodeDecodeError, EOFError) as e:
        raise ValueError(f"{path} is not a patient-jax exported predict: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path}: format {meta.get('format') if isinstance(meta, dict) else meta!r}, expected "
                         f"{FORMAT!r} (re-export it with this version's patient-jax export)")
    for k in ("inputs", "outputs", "version"):
        if k not in meta:
            raise ValueError(f"{path}: its meta lacks {k!r}")
    return blob.tobytes(), meta


def read_exported_meta(path) -> dict:
    """The meta of an exported file (the shapes, the version, the weights), without loading the function."""
    return _read(Path(path))[1]


class ExportedPredict:
    """`run(rgbd, K) -> {name: array}`: the exported `predict` (module docstring). `meta`: the
    file's meta; `input_shapes`: `{"rgbd": (B, H, W, 4), "K": (B, 3, 3)}`."""

    def __init__(self, exported, meta: dict, path: Path):
        import jax  # here: load_exported imported it already

        self._exp, self.meta, self.path = exported, meta, path
        # the compiler options the export recorded for this backend (patient_jax.xla's, on the CPU)
        opts = (meta.get("compiler_options") or {}).get(jax.default_backend())
        self._call = jax.jit(exported.call, compiler_options=opts) if opts else jax.jit(exported.call)
        self.input_shapes = {k: tuple(v["shape"]) for k, v in meta["inputs"].items()}
        self._dtypes = {k: np.dtype(v["dtype"]) for k, v in meta["inputs"].items()}

    def _check(self, name: str, x) -> np.ndarray:
        a = np.asarray(x)
        want, dt = self.input_shapes[name], self._dtypes[name]
        if a.shape != want:
            raise ValueError(f"exported predict ({self.path.name}): {name} has shape {a.shape}, the export takes "
                             f"{want} (batch {want[0]}); export again with --batch/--size for other shapes")
        if not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"exported predict: {name} must be numbers, got dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"exported predict: {name} has NaN or Inf values (mark missing depth with 0)")
        return a.astype(dt)

    def __call__(self, rgbd, K) -> dict:
        x, k = self._check("rgbd", rgbd), self._check("K", K)
        # predict's own input rules (infer.types.check_input), in numpy: this module imports no model code
        if np.any(x[..., 3] < 0):
            raise ValueError("exported predict: depth (channel 3) must be metres >= 0 (0 = missing)")
        rgb = x[..., :3]
        if rgb.min() < 0 or rgb.max() > 255:
            raise ValueError(f"exported predict: RGB must be in [0, 1] or [0, 255], got [{rgb.min():.3g}, "
                             f"{rgb.max():.3g}]")
        if rgb.max() > 1.0:  # 0-255 values in a float array, as predict scales them
            x = np.concatenate([rgb / np.float32(255.0), x[..., 3:]], -1)
        if np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
            raise ValueError("exported predict: intrinsics must have positive focal lengths")
        out = self._call(x, k)
        return dict(zip(self.meta["outputs"], out))


def load_exported(path) -> ExportedPredict:
    """An exported `predict` file -> a callable from `rgbd [B, H, W, 4]` (RGB in [0, 1], depth in
    metres) and `K [B, 3, 3]` to `predict`'s outputs as a dict of arrays (`Prediction`'s fields)."""
    from jax import export  # here: only a caller that runs an export pays for importing jax

    path = Path(path)
    blob, meta = _read(path)
    try:
        exp = export.deserialize(bytearray(blob))
    except Exception as e:  # noqa: BLE001 - a corrupt payload fails in flatbuffers, any type
        raise ValueError(f"{path}: the serialised function cannot be read: {e}") from None
    return ExportedPredict(exp, meta, path)
