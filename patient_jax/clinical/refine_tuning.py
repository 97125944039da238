"""`refine`'s weights chosen on the validation split: one `RefineConfig` field at a time swept
around the defaults, on fresh validation frames with each rig calibrated on its empty-table
frame (as the study and the quickstart run it), judged by the refined mesh's absolute
(camera-frame) MPJPE over every frame.

    run_refine_sweep("out/tune_refine", {"w_keypoints": (0.05, 0.2, 0.8), "w_pose": (0.01, 0.05, 0.2)})

Only validation subjects (danaLab 81-90) are accepted. A field keeps its current value unless
another beats it by more than `tie_mm`. Writes `sweep.json`, `sweep.csv`,
`frames.csv` (every frame under every value, and `predict` alone: the mesh and isocentering errors,
the mesh's lowest vertex, and its trunk's, above the calibrated table, beside the true mesh's, the
start refine kept and the facing head's estimate)
and `REPORT.md`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from data_synth.slp_layout import COVERS
from patient_jax.clinical.study import PROTOCOLS, calibrate_rigs, isocenter_errors
from patient_jax.evaluate.meshes import mesh_errors, true_meshes
from patient_jax.evaluate.report import md_table, write_markdown
from patient_jax.evaluate.tuning import choose, validation_frames, validation_subjects
from patient_jax.geometry.table import table_from_extrinsics
from patient_jax.infer.batching import predict_all, refine_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.fitting import RefineConfig, trunk_mask
from patient_jax.metrics import per_cover

__all__ = ["run_refine_sweep", "lowest_vertex"]

FRAME_METRICS = ("abs_mpjpe", "mpjpe", "pa_mpjpe", "pve_t_sc", "transl_err")
NO_WORSE = ("abs_mpjpe", "mpjpe", "pa_mpjpe", "pve_t_sc")  # refine against predict, under every cover


def lowest_vertex(vertices, tables, mask=None) -> np.ndarray:
    """`[N]` metres: each mesh's lowest vertex above its table (`vertices [N, V, 3]` camera frame,
    one `TablePlane` per mesh; `mask [V]` bool: among those vertices only); negative where the
    mesh sinks into the table."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 3 or v.shape[-1] != 3 or len(tables) != len(v):
        raise ValueError(f"lowest_vertex: expected vertices [N, V, 3] and N tables, got {v.shape} and "
                         f"{len(tables)} tables")
    m = np.ones(v.shape[1], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (v.shape[1],) or not m.any():
        raise ValueError(f"lowest_vertex: mask must be [{v.shape[1]}] bool with a vertex set, got {m.shape}")
    return np.array([float(np.min(v[i][m] @ np.asarray(t.normal, np.float64) + t.offset))
                     for i, t in enumerate(tables)])


def run_refine_sweep(out, fields: dict, weights: str = "synthetic-small", data=None, subjects=range(81, 91),
                     frames: int = 1, seed: int = 4343, batch: int = 8, progress: bool = True,
                     tie_mm: float = 1.0, base: dict | None = None, criterion: str = "iso_mm",
                     no_worse: bool = True) -> Path:
    """Sweep each `fields[name]` (values of that `RefineConfig` field, the others at their
    defaults, or at `base`'s values) on `frames` poses of the validation `subjects` (rendered with empty-table frames,
    scene seed `seed`, or read from `data`). With `no_worse`, a value is eligible only where the
    refined mesh is no worse than `predict`'s on every mesh metric (`NO_WORSE`) under every cover
    (`evaluate.tuning.choose`'s `eligible`; when no value is, every one is). Returns `OUT/REPORT.md`."""
    subjects = validation_subjects(subjects, "run_refine_sweep")
    if criterion not in ("iso_mm", "abs_mpjpe"):
        raise ValueError(f"run_refine_sweep: criterion must be 'iso_mm' or 'abs_mpjpe', got {criterion!r}")
    known = {f.name for f in dataclasses.fields(RefineConfig)}
    base = dict(base or {})
    bad = sorted((set(fields) | set(base)) - known)
    if bad or not fields:
        raise ValueError(f"run_refine_sweep: {bad or 'no fields'} not RefineConfig fields")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root, rows = validation_frames(out, data, subjects, frames, seed, progress, "run_refine_sweep", empty=True)
    calib = calibrate_rigs(root, "danaLab", rows)
    missing = sorted({r["subject"] for r in rows} - set(calib))
    if missing:
        raise FileNotFoundError(f"run_refine_sweep: no empty-table frame for subjects {missing} under {root}")
    tables = [calib[r["subject"]] for r in rows]
    params = load_pretrained(weights)
    body, cover = params.body, np.array([r["cover"] for r in rows])
    truth = true_meshes(rows, body)
    pred = predict_all(params, rows, batch, progress, tables)  # as the study: the calibrated table
    alone = per_cover(mesh_errors(pred.keypoints3d, pred.betas, truth, body, pred.joints3d), cover)

    per_frame = []  # (field, value, frame, mesh errors, isocentering errors, lowest vertex): frames.csv
    true_tables = [table_from_extrinsics(R, t) for R, t in zip(truth["R"], truth["t"])]
    trunk = np.asarray(trunk_mask(body))  # refine's `sink` term's trunk
    true_low = [lowest_vertex(truth["vertices"], true_tables), lowest_vertex(truth["vertices"], true_tables, trunk)]

    def frame_rows(name, value, me, e, low, kept):
        for i, r in enumerate(rows):
            per_frame.append([name, value, r["subject"], COVERS[r["cover"]], r["frame"],
                              *[f"{me[k][i]:.1f}" for k in FRAME_METRICS],
                              *[f"{e[q]['error'][i]:.1f}" for q in PROTOCOLS],
                              *[f"{1000 * a[i]:.1f}" for a in (low[0], true_low[0], low[1], true_low[1])],
                              *(("", "") if kept is None else (int(kept["hypothesis"][i]), f"{kept['facing'][i]:.2f}"))])

    def iso(p, name=None, value=None, me=None, kept=None):
        e = isocenter_errors(body, p, truth, tables)
        if me is not None:
            frame_rows(name, value, me, e,
                       [lowest_vertex(p.vertices, tables), lowest_vertex(p.vertices, tables, trunk)], kept)
        out = {"all": {q: float(np.mean(e[q]["error"])) for q in PROTOCOLS}}
        for i, c in enumerate(COVERS):
            if (cover == i).any():
                out[c] = {q: float(np.mean(e[q]["error"][cover == i])) for q in PROTOCOLS}
        for g in out.values():
            g["mean"] = float(np.mean([g[q] for q in PROTOCOLS]))
            g["max"] = float(max(np.max(e[q]["error"]) for q in PROTOCOLS))
        return out

    alone_iso = iso(pred, "predict", "", mesh_errors(pred.keypoints3d, pred.betas, truth, body, pred.joints3d))
    start = dataclasses.replace(RefineConfig(), **{k: type(getattr(RefineConfig(), k))(v) for k, v in base.items()})
    res, choice = {}, {}
    fits = {}  # the current values' fit (refined, frame errors, seconds): made once, not once per field swept
    for name, values in fields.items():
        res[name] = []
        for v in values:
            cfg = dataclasses.replace(start, **{name: type(getattr(start, name))(v)})
            if cfg in fits:
                ref, fe, seconds, kept = fits[cfg]
            else:
                t0 = time.perf_counter()
                ref, _, _, kept = refine_all(body, pred, rows, cfg, tables, batch, progress,
                                             keep=("hypothesis", "facing"))
                kept = {k: np.asarray(a) for k, a in kept.items()}
                fe = mesh_errors(ref.keypoints3d, ref.betas, truth, body, ref.joints3d)
                seconds = time.perf_counter() - t0
                if cfg == start:
                    fits[cfg] = (ref, fe, seconds, kept)
            me = per_cover(fe, cover)
            res[name].append({"value": v, "seconds": seconds, "results": me, "iso": iso(ref, name, v, fe, kept)})
        current = getattr(start, name)
        score = (lambda r: r["iso"]["all"]["mean"]) if criterion == "iso_mm" else (
            lambda r: r["results"]["all"]["abs_mpjpe"])
        for r in res[name]:
            r["no_worse"] = all(r["results"][c][m] <= alone[c][m] for c in alone if c != "all" for m in NO_WORSE)
        eligible = {r["value"] for r in res[name] if r["no_worse"]} if no_worse else None
        best, chosen = choose({r["value"]: score(r) for r in res[name]}, current, tie_mm, eligible)
        choice[name] = {"lowest": best, "current": current, "chosen": chosen}
    info = {"weights": str(weights), "subjects": subjects, "frames": len(rows), "tie_mm": tie_mm, "base": base,
            "seed": seed if data is None else f"of {root}", "split": "validation (danaLab 81-90)", "data": "synthetic",
            "predict": alone, "predict_iso": alone_iso, "choice": choice, "criterion": criterion,
            "no_worse": list(NO_WORSE) if no_worse else []}
    (out / "sweep.json").write_text(json.dumps({"info": info, "sweep": res}, indent=2, default=float))
    covers = ["all", *[c for c in COVERS if c in alone]]
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["field", "value", "cover", "frames", "abs_mpjpe", "mpjpe", "pa_mpjpe", "transl_err"])
        for name, rs in res.items():
            for r in rs:
                for c, g in r["results"].items():
                    w.writerow([name, r["value"], c, g["frames"], *[f"{g[k]:.1f}" for k in
                                                                  ("abs_mpjpe", "mpjpe", "pa_mpjpe", "transl_err")]])
    with open(out / "frames.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["field", "value", "subject", "cover", "frame", *FRAME_METRICS, *[f"iso_{q}" for q in PROTOCOLS],
                    "lowest_mm", "true_lowest_mm", "trunk_lowest_mm", "true_trunk_lowest_mm", "hypothesis", "facing"])
        w.writerows(per_frame)
    lines = ["# `refine`'s weights on the validation split (synthetic data only)", "",
             f"Weights `{weights}`; danaLab validation subjects {subjects[0]}-{subjects[-1]}, {len(rows)} full frames "
             f"(scene seed {info['seed']}), each rig calibrated on its empty-table frame. Chosen by "
             f"{'the isocentering error (mean over abdomen, thorax, head of the mean centre-height error, mm)' if criterion == 'iso_mm' else 'the absolute MPJPE'}"
             f"; the tables give the refined mesh's absolute (camera-frame) MPJPE, mm, 14 keypoints, and the "
             f"isocentering error per cover (mean of the three protocols, mm; max over them); one field at a "
             f"time, the others at their defaults"
             f"{' but ' + ', '.join(f'{k} = {v}' for k, v in base.items()) if base else ''}. A field keeps its "
             f"current value unless another beats it by more than {tie_mm} mm"
             f"{'; only values no worse than predict on every mesh metric (' + ', '.join(NO_WORSE) + ') under every cover are eligible (column no worse; if none is, all are)' if no_worse else ''}.",
             "",
             "`predict` alone: abs MPJPE " + ", ".join(f"{c} {alone[c]['abs_mpjpe']:.1f}" for c in covers) +
             " mm; isocentering " + ", ".join(f"{c} {alone_iso[c]['mean']:.1f}" for c in covers) + " mm; PA-MPJPE " +
             ", ".join(f"{c} {alone[c]['pa_mpjpe']:.1f}" for c in covers) + " mm. Per frame: `frames.csv`.", ""]
    for name, rs in res.items():
        ch = choice[name]
        lines += [f"## {name}: default {ch['current']}, lowest {ch['lowest']}, chosen **{ch['chosen']}**", ""]
        lines += md_table([name, *[f"{c} MPJPE" for c in covers], *[f"{c} iso" for c in covers], "iso max",
                           "PA-MPJPE " + " / ".join(covers[1:]), "no worse", "s"],
                          [[r["value"], *[f"{r['results'][c]['abs_mpjpe']:.1f}" for c in covers],
                            *[f"{r['iso'][c]['mean']:.1f}" for c in covers], f"{r['iso']['all']['max']:.1f}",
                            " / ".join(f"{r['results'][c]['pa_mpjpe']:.1f}" for c in covers[1:]),
                            "yes" if r["no_worse"] else "no", f"{r['seconds']:.0f}"] for r in rs])
        lines.append("")
    return write_markdown(out / "REPORT.md", lines)
