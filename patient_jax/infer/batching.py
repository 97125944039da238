"""Fixed-size batches over many examples: one compile, the last batch padded.

Letters: N examples, b the batch size.

- `batched_apply(fn, arrays, batch)`: `fn` (jitted by the caller) over a pytree of numpy
  arrays `[N, ...]` in batches of `batch`, the last one padded by repeating its last row, the
  outputs cut back to `N`. Every loop of that shape in the project goes through it.
- `predict_all(params, rows, batch)`, `refine_all(body, pred, rows, ...)`: `predict` and
  `refine` over frames (`data.frames.load_frames`' rows).
"""

from __future__ import annotations

import jax
import numpy as np
from tqdm import tqdm

from patient_jax.data.frames import stack_rows
from patient_jax.infer.fitting import RefineConfig, refine
from patient_jax.infer.pipeline import predict
from patient_jax.infer.types import Prediction

__all__ = ["batched_apply", "predict_all", "refine_all"]


def batched_apply(fn, arrays, batch: int = 64, progress: bool = False, desc: str = "batches"):
    """`fn(part) -> pytree` over `arrays` (a pytree of `[N, ...]` arrays) in batches of `batch`
    (the last padded with copies of its last row, so `fn` sees one shape); returns `fn`'s
    outputs concatenated over the `N` examples (numpy)."""
    if batch < 1:
        raise ValueError(f"batched_apply: batch must be >= 1, got {batch}")
    leaves = jax.tree.leaves(arrays)
    if not leaves or len({len(x) for x in leaves}) != 1:
        raise ValueError(f"batched_apply: expected arrays with one common first dimension, got "
                         f"{sorted({len(x) for x in leaves})}")
    n = len(leaves[0])
    outs = []
    for i in tqdm(range(0, n, batch), desc=desc, unit="batch", disable=not progress):
        m = min(batch, n - i)
        part = jax.tree.map(lambda v: np.concatenate([v[i:i + m], np.repeat(v[i + m - 1:i + m], batch - m, 0)])
                            if m < batch else v[i:i + m], arrays)
        o = jax.device_get(fn(part))
        outs.append(jax.tree.map(lambda x: np.asarray(x)[:m], o))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


def predict_all(params, rows, batch: int = 8, progress: bool = True, tables=None) -> Prediction:
    """`predict` over `rows` (`rgbd`, `K` each) in batches of `batch`: one `Prediction [N, ...]`;
    `tables`: one calibrated `TablePlane` per row (`predict`'s `table`), else each frame's own fit."""
    data = {"rgbd": stack_rows(rows, "rgbd"), "K": stack_rows(rows, "K"), "index": np.arange(len(rows))}

    def one(b):
        tabs = None if tables is None else [tables[int(j)] for j in b["index"]]
        return predict(params, b["rgbd"], b["K"], tabs)

    return batched_apply(one, data, batch, progress, "predict")


def refine_all(body, pred: Prediction, rows, config: RefineConfig | None = None, tables=None, batch: int = 8,
               progress: bool = True, keep: tuple = ()):
    """`refine` over `rows` in batches of `batch`; `tables` (one `TablePlane` per row) for the
    table term, else each frame's own fit. Returns `(refined, before, after)`: the refined
    predictions and the loss terms `{name: [N]}` before and after; with `keep` (names of
    `refine`'s aux entries, e.g. "quality"), `(refined, before, after, {name: [N, ...]})`."""
    config = RefineConfig() if config is None else config
    data = {"pred": pred, "rgbd": stack_rows(rows, "rgbd"), "K": stack_rows(rows, "K"),
            "index": np.arange(len(rows))}

    def one(b):
        tabs = None if tables is None else [tables[int(j)] for j in b["index"]]
        r, aux = refine(body, b["pred"], b["rgbd"], b["K"], config, tabs)
        return r, aux["before"], aux["after"], {k: aux[k] for k in keep}

    r, before, after, kept = batched_apply(one, data, batch, progress, "refine")
    return (r, before, after, kept) if keep else (r, before, after)
