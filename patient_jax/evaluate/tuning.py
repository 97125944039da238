"""Choices made on the validation split: one `PredictConfig` field swept over values, full-frame
`predict` on validation frames, the best value by the fused 2D error.

    run_sweep("out/tune", field="plane_below", values=(0.05, 0.1, 0.2, 0.3, 0.5))

Only validation subjects (danaLab 81-90) are accepted: the test split is for the final figures.
Writes `sweep.json` (every value's per-cover figures and the choice), `sweep.csv` and `REPORT.md`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import smpl
from data_synth.slp import write_slp
from data_synth.slp_layout import COVERS, split_subjects
from patient_jax.data.frames import load_frames
from patient_jax.evaluate.frames import evaluate_predictions
from patient_jax.evaluate.report import md_table, write_markdown
from patient_jax.infer.batching import predict_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.types import PredictConfig, PredictParams

__all__ = ["run_sweep", "sweep", "validation_subjects", "validation_frames", "choose", "read_choice"]


def validation_subjects(subjects, what: str) -> list[int]:
    """`subjects` as ids, all of them danaLab validation subjects; a ValueError naming `what` else."""
    subjects = [int(s) for s in subjects]
    val = set(split_subjects("danaLab", "val"))
    if not subjects or not set(subjects) <= val:
        raise ValueError(f"{what}: choices are made on validation subjects ({min(val)}-{max(val)}) only, got "
                         f"{subjects}")
    return subjects


def validation_frames(out: Path, data, subjects: list[int], frames: int, seed: int, progress: bool, what: str,
                      empty: bool = False) -> tuple[Path, list[dict]]:
    """`(root, rows)`: `frames` poses of `subjects` rendered into `out/slp` (scene seed `seed`, with
    empty-table frames when `empty`), or read from `data`; `data.frames.load_frames`' rows."""
    root = Path(data) if data is not None else Path(out) / "slp"
    if data is None:
        write_slp(root, smpl.load("open"), subjects, frames, seed=seed, progress=progress, empty=empty)
    rows = [r for r in load_frames(root, "danaLab", subjects) if r["subject"] in subjects]
    if not rows:
        raise FileNotFoundError(f"{what}: no frames of validation subjects {subjects} under {root}")
    return root, rows


def choose(err: dict, current, tie: float, eligible=None):
    """`(lowest, chosen)` of `{value: error}`: the lowest, but `current` is kept when within `tie` of it.
    With `eligible` (a set of values; when it holds none of `err`'s, every value is): the choice
    is among those only, the lowest reported among them too; when `current` is not eligible, the
    first eligible value in `err`'s order (the sweep's: the smallest departure first) stands in
    for it."""
    pool = [v for v in err if eligible is None or v in eligible] or list(err)
    best = min(pool, key=err.get)
    if current not in pool and eligible is not None:
        current = pool[0]
    return best, (current if current in pool and err[current] <= err[best] + tie else best)


def read_choice(path) -> tuple[str, float]:
    """A `run_sweep` `sweep.json` -> `(field, chosen value)`; a clear error for a missing file,
    one that is not a sweep, or a sweep that was not made on the validation split."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep file not found: {path} (experiments/tune_predict.py writes OUT/sweep.json)")
    try:
        info = json.loads(path.read_text())["info"]
        field, chosen, split = info["field"], info["chosen"], str(info["split"])
    except (ValueError, KeyError, TypeError) as e:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not a tune_predict sweep.json (info.field, info.chosen, info.split): {e}") from None
    if not split.startswith("validation"):
        raise ValueError(f"{path}: the sweep was made on {split!r}; only the validation split decides a setting")
    if field not in {f.name for f in dataclasses.fields(PredictConfig)}:
        raise ValueError(f"{path}: {field!r} is not a PredictConfig field")
    return field, chosen


def sweep(params, rows, field: str, values, batch: int = 8, progress: bool = True) -> list[dict]:
    """`predict` with `params.config.<field>` set to each of `values` over `rows`
    (`data.frames.load_frames`'); per value, `evaluate_predictions`' per-cover figures."""
    if field not in {f.name for f in dataclasses.fields(PredictConfig)}:
        raise ValueError(f"sweep: {field!r} is not a PredictConfig field")
    if not isinstance(params, PredictParams):
        raise ValueError(f"sweep: params must be a PredictParams (load_pretrained), got {type(params).__name__}")
    kind = type(getattr(params.config, field))
    if kind is int and any(float(v) != int(v) for v in values):
        raise ValueError(f"sweep: {field} takes whole numbers, got {list(values)}")
    out = []
    for v in values:
        v = kind(v) if kind in (int, float) else v  # "--values 1,2" arrives as floats
        p = params.replace(config=dataclasses.replace(params.config, **{field: v}))
        t0 = time.perf_counter()
        res = evaluate_predictions(predict_all(p, rows, batch, progress), rows, params.body)
        out.append({"value": v, "seconds": time.perf_counter() - t0, "results": res})
    return out


def run_sweep(out, field: str, values, weights: str = "synthetic-small", data=None, subjects=range(81, 91),
              frames: int = 2, seed: int = 4242, batch: int = 8, progress: bool = True, tie_px: float = 0.25) -> Path:
    """Render `frames` poses of the validation `subjects` (scene seed `seed`; or read them from
    `data`), sweep `field` over `values` with `weights`, and choose by the fused (RGBD) 2D MPJPE
    over every frame: the lowest, except that the weights' current value is kept when it is
    within `tie_px` of the lowest (what 60 frames cannot separate is no reason to change).
    Returns `OUT/REPORT.md`."""
    subjects = validation_subjects(subjects, "run_sweep")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root, rows = validation_frames(out, data, subjects, frames, seed, progress, "run_sweep")
    params = load_pretrained(weights)
    res = sweep(params, rows, field, values, batch, progress)
    current = getattr(params.config, field)
    best, chosen = choose({r["value"]: r["results"]["all"]["RGBD mpjpe_px"] for r in res}, current, tie_px)
    info = {"field": field, "values": list(values), "lowest": best, "current": current, "tie_px": tie_px,
            "chosen": chosen, "weights": str(weights),
            "subjects": subjects, "frames": len(rows), "seed": seed if data is None else f"of {root}",
            "split": "validation (danaLab 81-90)", "data": "synthetic" if data is None else str(root)}
    (out / "sweep.json").write_text(json.dumps({"info": info, "sweep": res}, indent=2, default=float))
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([field, "cover", "frames", "RGBD mpjpe_px", "RGBD pck03_%", "RGB mpjpe_px", "D mpjpe_px"])
        for r in res:
            for c, g in r["results"].items():
                w.writerow([r["value"], c, g["frames"], f"{g['RGBD mpjpe_px']:.2f}", f"{g['RGBD pck03_%']:.1f}",
                            f"{g['RGB mpjpe_px']:.2f}", f"{g['D mpjpe_px']:.2f}"])
    covers = ["all", *[c for c in COVERS if c in res[0]["results"]]]
    verdict = (f"the weights' value {current} is it" if best == current else
               f"the weights' value {current} is {'' if chosen == current else 'not '}within {tie_px} px of it")
    lines = [f"# `PredictConfig.{field}` chosen on the validation split (synthetic data only)", "",
             f"Weights `{weights}`; danaLab validation subjects {subjects[0]}-{subjects[-1]}, {len(rows)} full "
             f"frames (scene seed {info['seed']}); full-frame `predict`. Fused (RGBD) 2D MPJPE, depth-frame px, "
             f"all 14 joints; PCK@0.3 in brackets. Lowest MPJPE over all frames: {field} = {best}; {verdict}. "
             f"Chosen: **{field} = {chosen}**.",
             ""]
    lines += md_table([field, *covers], [[r["value"], *[f"{r['results'][c]['RGBD mpjpe_px']:.2f} "
                                                        f"({r['results'][c]['RGBD pck03_%']:.1f})" for c in covers]]
                                         for r in res])
    return write_markdown(out / "REPORT.md", lines)
