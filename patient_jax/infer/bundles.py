"""Bundles: a `PredictParams` as one `.npz` (float16 weights by default; no pickle,
`allow_pickle=False`), and the shipped weights by name.

- `save_bundle(params, path)` / `load_bundle(path)`: the four networks' variables and the
  config; every array is checked against the config's networks when read.
- `load_pretrained(name_or_path)`: the shipped weights (`PRETRAINED`) or any bundle.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from patient_jax.infer.networks import variable_shapes
from patient_jax.infer.types import PredictConfig, PredictParams
from patient_jax.models.transfer import flatten_variables, nest_paths

__all__ = ["save_bundle", "load_bundle", "load_pretrained", "is_bundle", "PRETRAINED", "BUNDLE_FORMAT",
           "BUNDLE_PARTS"]

PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "pretrained"
# synthetic-small: the shipped weights (v2); synthetic-small-v1: the first ones, kept as v2's
# starting point for the detectors and for comparison (MODEL_CARD.md)
PRETRAINED = {"synthetic-small": PRETRAINED_DIR / "synthetic-small.npz",
              "synthetic-small-v1": PRETRAINED_DIR / "synthetic-small-v1.npz"}
BUNDLE_FORMAT = "patient-jax-bundle-1"


BUNDLE_PARTS = ("rgb", "depth", "fusion", "regressor")


def save_bundle(params: PredictParams, path, dtype: str = "float16", meta: dict | None = None) -> Path:
    """Write `params` (without the body model, named by `config.body_model`) as one `.npz`:
    `"<part>/<collection>/<module>/.../<leaf>"` for the four networks, floating arrays in
    `dtype` ("float16" or "float32"), the config (and `meta`) as JSON text."""
    if dtype not in ("float16", "float32"):
        raise ValueError(f"save_bundle: dtype must be 'float16' or 'float32', got {dtype!r}")
    flat = {}
    for part in BUNDLE_PARTS:
        for (col, name), leaf in flatten_variables(getattr(params, part)).items():
            a = np.asarray(leaf)
            flat[f"{part}/{col}/{name}"] = a.astype(dtype) if np.issubdtype(a.dtype, np.floating) else a
    flat["__format__"] = np.array(BUNDLE_FORMAT)
    flat["__config__"] = np.array(json.dumps(dataclasses.asdict(params.config)))
    flat["__meta__"] = np.array(json.dumps(meta or {}))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **flat)
    tmp.rename(path)
    return path


_BUNDLES: dict = {}  # (path, mtime, size, body) -> PredictParams: params are immutable, reading costs seconds


def load_bundle(path, body: smpl.BodyModel | None = None) -> PredictParams:
    """A `save_bundle` file -> `PredictParams` (float32). `body`: the body model to use
    (default: `smpl.load(config.body_model)`, the open model for the shipped weights).
    Every array is checked against the config's networks: a missing, extra or misshapen
    entry is a ValueError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bundle not found: {path} (make one with `patient-jax bundle`)")
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size, None if body is None else id(body))
    if key not in _BUNDLES:
        if len(_BUNDLES) > 4:
            _BUNDLES.clear()
        _BUNDLES[key] = _read_bundle(path, body)
    return _BUNDLES[key]


def _read_bundle(path: Path, body) -> PredictParams:
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise ValueError(f"cannot read bundle {path}: {type(e).__name__}: {e}") from None
    if str(flat.pop("__format__", "")) != BUNDLE_FORMAT:
        raise ValueError(f"{path} is not a patient-jax bundle (no {BUNDLE_FORMAT!r} marker)")
    try:
        raw = json.loads(str(flat.pop("__config__")))
        flat.pop("__meta__", None)
        known = {f.name for f in dataclasses.fields(PredictConfig)}
        raw.setdefault("depth_input", "median")  # bundles from before the table input: the crop-median input
        cfg = PredictConfig(**{k: v for k, v in raw.items() if k in known})
    except (KeyError, TypeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path}: bad or missing config: {e}") from None
    body = smpl.load(cfg.body_model) if body is None else body
    ref = dict(zip(BUNDLE_PARTS, variable_shapes(cfg)))
    parts = {}
    for part in BUNDLE_PARTS:
        want = {f"{part}/{c}/{n}": leaf for (c, n), leaf in flatten_variables(ref[part]).items()}
        have = {k: v for k, v in flat.items() if k.startswith(part + "/")}
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        if missing or extra:
            raise ValueError(f"{path}: the {part} weights do not match the config's network "
                             f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                             f"unexpected {extra[:3]}{'...' if len(extra) > 3 else ''})")
        for k, leaf in want.items():
            if have[k].shape != leaf.shape:
                raise ValueError(f"{path}: {k} has shape {have[k].shape}, the config's network needs {leaf.shape}")
            if not np.all(np.isfinite(have[k])):
                raise ValueError(f"{path}: {k} has non-finite values")
        parts[part] = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32),
                                   nest_paths({k[len(part) + 1:]: v for k, v in have.items()}))
    return PredictParams(**parts, body=body, config=cfg)


def bundle_meta(name_or_path) -> dict:
    """The `meta` dict a bundle was saved with (shipped weights by name, or a bundle path):
    for `patient-jax bundle`'s, the runs each part came from."""
    p = PRETRAINED.get(str(name_or_path), Path(name_or_path))
    if not is_bundle(p):
        raise ValueError(f"{name_or_path} is not a patient-jax bundle (a shipped name {sorted(PRETRAINED)} or a "
                         f"`patient-jax bundle` file)")
    with np.load(p, allow_pickle=False) as z:
        try:
            meta = json.loads(str(z["__meta__"])) if "__meta__" in z.files else {}
        except ValueError as e:
            raise ValueError(f"{p}: bad meta: {e}") from None
    return meta if isinstance(meta, dict) else {}


def is_bundle(name_or_path) -> bool:
    """Whether `name_or_path` names shipped weights (`PRETRAINED`) or is a bundle file (its
    `__format__` marker; any other file, or an unreadable one, is not)."""
    if str(name_or_path) in PRETRAINED:
        return True
    p = Path(name_or_path)
    if not p.is_file():
        return False
    try:
        with np.load(p, allow_pickle=False) as z:
            return "__format__" in z.files and str(z["__format__"]) == BUNDLE_FORMAT
    except Exception:  # noqa: BLE001 - not an npz at all
        return False


def load_pretrained(name_or_path: str | Path = "synthetic-small", body: smpl.BodyModel | None = None) -> PredictParams:
    """The shipped weights by name (`PRETRAINED`: "synthetic-small", trained on synthetic
    SLP scenes only, see `patient_jax/pretrained/MODEL_CARD.md`), or any `save_bundle` /
    `patient-jax bundle` file by path."""
    key = str(name_or_path)
    if key in PRETRAINED:
        if not PRETRAINED[key].is_file():
            raise FileNotFoundError(f"the shipped weights {key!r} are missing from the package ({PRETRAINED[key]})")
        return load_bundle(PRETRAINED[key], body)
    p = Path(name_or_path)
    if not p.exists():
        raise FileNotFoundError(f"no weights named {key!r}: choose one of {sorted(PRETRAINED)} or give a bundle "
                                f"path (patient-jax bundle makes one from training runs)")
    return load_bundle(p, body)
