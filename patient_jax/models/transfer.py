"""Move weights between models by name, with a report.

Variables are nested dicts (`{"params": ..., "batch_stats": ...}`, as Flax's
`init` returns them). A leaf's name is its path inside its collection,
joined by "/" (e.g. "backbone/stem1/conv/kernel"). `transfer_params` copies
every source leaf whose name, with `src_prefix` replaced by `dst_prefix`,
exists in the destination with the same shape; the rest stays as in `dst`. With
`widen_inputs`, a kernel `[..., C_in, C_out]` whose source has fewer input channels (a
depth stem of 1 channel into one of 2) fills the destination's first input channels, the
others zero: the network computes what the source did while the new channels start silent.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["TransferReport", "transfer_params", "flatten_variables", "nest_paths"]


@dataclasses.dataclass
class TransferReport:
    matched: list[str]  # destination names that received a source leaf
    shape_mismatch: list[tuple[str, tuple, tuple]]  # (destination name, source shape, destination shape), skipped
    skipped: list[str]  # source names with no destination (or outside src_prefix)
    missing: list[str]  # destination names left as they were (no source leaf)
    widened: list[tuple[str, tuple, tuple]] = dataclasses.field(default_factory=list)  # copied into more inputs

    def __str__(self) -> str:
        lines = [f"matched {len(self.matched)}, shape mismatch {len(self.shape_mismatch)}, "
                 f"skipped {len(self.skipped)} (source only), missing {len(self.missing)} (destination kept)"
                 + (f", widened {len(self.widened)}" if self.widened else "")]
        for n, a, b in self.widened:
            lines.append(f"  widened: {n}: source {a} into the first input channels of {b}, the rest 0")
        for n, a, b in self.shape_mismatch:
            lines.append(f"  shape mismatch: {n}: source {a} vs destination {b}")
        for title, names in (("skipped", self.skipped), ("missing", self.missing)):
            if names:
                lines.append(f"  {title}, by module: " + ", ".join(f"{k} ({n})" for k, n in _group(names).items()))
        return "\n".join(lines)


def _group(names: list[str]) -> dict[str, int]:
    """Counts by collection/top-level module, e.g. {"params/head": 2}."""
    out: dict[str, int] = {}
    for n in names:
        parts = n.split("/")
        key = "/".join(parts[:2]) if len(parts) > 2 else n
        out[key] = out.get(key, 0) + 1
    return out


def flatten_variables(tree: Mapping) -> dict[tuple[str, str], Any]:
    """`{collection: nested}` -> `{(collection, "a/b/c"): leaf}`."""
    if not isinstance(tree, Mapping):
        raise ValueError(f"expected a variables dict {{collection: params}}, got {type(tree).__name__}")
    out = {}
    for col, sub in tree.items():
        for path, leaf in jax.tree_util.tree_flatten_with_path(sub)[0]:
            out[(col, "/".join(str(getattr(k, "key", k)) for k in path))] = leaf
    return out


def nest_paths(flat: Mapping[str, Any]) -> dict:
    """`{"a/b/c": leaf}` -> `{"a": {"b": {"c": leaf}}}`: "/"-joined paths (the npz files' keys) as a nested tree."""
    out: dict = {}
    for k, v in flat.items():
        d = out
        parts = k.split("/")
        for q in parts[:-1]:
            d = d.setdefault(q, {})
        d[parts[-1]] = v
    return out


def _prefix(p: str) -> str:
    p = p.strip("/")
    return p + "/" if p else ""


def _set(tree: dict, path: list[str], value):
    for k in path[:-1]:
        tree = tree[k]
    tree[path[-1]] = value


def _copy(tree):
    if isinstance(tree, Mapping):
        return {k: _copy(v) for k, v in tree.items()}
    return tree


def _widens(a: tuple, b: tuple) -> bool:
    return len(a) == len(b) >= 2 and a[:-2] == b[:-2] and a[-1] == b[-1] and a[-2] < b[-2]


def transfer_params(src: Mapping, dst: Mapping, src_prefix: str = "", dst_prefix: str = "",
                    strict: bool = False, widen_inputs: bool = False) -> tuple[dict, TransferReport]:
    """Copy `src` leaves into (a copy of) `dst` by name; see the module docstring.

    Example: a SimSiam-pretrained HRNet (`SimSiam(backbone=HRNet(...))`, leaves
    "backbone/...") into the depth branch of `RGBDKeypointNet` (leaves "depth/..."):
    `transfer_params(simsiam_vars, net_vars, "backbone", "depth")`.
    `strict=True` raises `ValueError` if anything is mismatched or missing.
    Returns `(new variables, TransferReport)`.
    """
    fs, fd = flatten_variables(src), flatten_variables(dst)
    sp, dp = _prefix(src_prefix), _prefix(dst_prefix)
    out = _copy(dst)
    matched, mismatch, skipped, widened = [], [], [], []
    used = set()
    for (col, name), leaf in sorted(fs.items()):
        if not name.startswith(sp):
            skipped.append(f"{col}/{name}")
            continue
        target = (col, dp + name[len(sp):])
        if target not in fd:
            skipped.append(f"{col}/{name}")
            continue
        if not isinstance(leaf, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(leaf, np.float64))):
            raise ValueError(f"transfer_params: source leaf {col}/{name} has NaN or Inf values")
        a, b = tuple(np.shape(leaf)), tuple(np.shape(fd[target]))
        if a != b and widen_inputs and _widens(a, b):
            wide = np.zeros(b, np.asarray(fd[target]).dtype)
            wide[..., :a[-2], :] = np.asarray(leaf)
            _set(out, [target[0]] + target[1].split("/"), jnp.asarray(wide))
            widened.append((f"{target[0]}/{target[1]}", a, b))
            used.add(target)
            continue
        if a != b:
            mismatch.append((f"{target[0]}/{target[1]}", a, b))
            continue
        _set(out, [target[0]] + target[1].split("/"), jnp.asarray(leaf, dtype=jnp.asarray(fd[target]).dtype))
        matched.append(f"{target[0]}/{target[1]}")
        used.add(target)
    missing = sorted(f"{c}/{n}" for (c, n) in fd if (c, n) not in used)
    report = TransferReport(matched, mismatch, skipped, missing, widened)
    if strict and (mismatch or missing):
        raise ValueError(f"transfer_params(strict=True): not every destination leaf was filled\n{report}")
    return out, report
