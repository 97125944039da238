"""Variables as flat `.npz` files (no pickle): keys `"collection/module/.../leaf"`.

`save_variables(path, variables)` / `load_variables(path)`; `load_init(path)` reads either
such a file, a run folder of the training scripts (its exported `backbone.npz`, else its
best checkpoint, chosen on the validation split, else its last), or, with `part`, one
network of a bundle (`patient-jax bundle`, or shipped weights by name such as
"synthetic-small-v1").
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from patient_jax.infer.bundles import BUNDLE_PARTS, is_bundle, load_pretrained
from patient_jax.infer.runs import load_checkpoint
from patient_jax.models.transfer import flatten_variables

__all__ = ["save_variables", "load_variables", "load_init"]


def save_variables(path, variables, prefix: str = "") -> Path:
    """Write the leaves of `variables` whose name starts with `prefix` (e.g. "backbone/")."""
    path = Path(path)
    flat = {f"{c}/{n}": np.asarray(v) for (c, n), v in flatten_variables(variables).items() if n.startswith(prefix)}
    if not flat:
        raise ValueError(f"save_variables: no leaves under {prefix!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **flat)
    tmp.rename(path)
    return path


def load_variables(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read weights file {path}: {e}") from None
    out: dict = {}
    for k, v in flat.items():
        parts = k.split("/")
        if len(parts) < 2 or not np.all(np.isfinite(v)):
            raise ValueError(f"{path}: bad entry {k!r} (expected 'collection/.../leaf' with finite values)")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def load_init(path, part: str | None = None) -> dict:
    """Variables from a `.npz` file, from a run folder (`backbone.npz`, else its checkpoint),
    or the `part` network ("rgb", "depth", "fusion", "regressor") of a bundle or shipped weights."""
    if is_bundle(path):
        if part not in BUNDLE_PARTS:
            raise ValueError(f"init: {path} is a bundle of four networks; say which one (part in {BUNDLE_PARTS}), "
                             f"got {part!r}")
        return jax.tree.map(np.asarray, getattr(load_pretrained(path), part))
    path = Path(path)
    if path.is_file():
        return load_variables(path)
    if not path.is_dir():
        raise FileNotFoundError(f"init: no such file or run folder: {path}")
    if (path / "backbone.npz").is_file():
        return load_variables(path / "backbone.npz")
    return load_checkpoint(path, "best")[0]
