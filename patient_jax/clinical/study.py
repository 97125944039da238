"""The clinical evaluation on synthetic data: CT isocentering as the paper's Table 5, and
`refine` against `predict` alone, per cover.

Letters: N frames, K = 14 keypoints, V vertices, J joints.

- `calibrate_rigs(root, lab, rows)`: each rig's `TablePlane` from its empty-table frame.
- `isocenter_errors(body, pred, truth, tables)`: per protocol and frame, the centre-height
  error in mm against the same definition on the true mesh and the true table.
- `run_study(...)`: render 40 held-out patients (their own seed, every cover, an empty-table
  frame each for the calibration), `predict`, `refine`, both evaluations; writes
  `metrics.json`, `frames.csv`, `REPORT.md` and side views (`experiments/evaluate_isocenter.py`).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import cv2
import jax
import numpy as np

import smpl
from data_synth.slp import write_slp
from data_synth.slp_layout import COVERS, empty_depth_path
from patient_jax.data.frames import load_frames, read_depth
from patient_jax.evaluate.meshes import mesh_errors, true_meshes
from patient_jax.evaluate.report import md_table, write_markdown
from patient_jax.geometry.table import save_calibration, table_from_extrinsics, table_plane
from patient_jax.infer.batching import predict_all, refine_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.clinical.isocentering import POOR_FIT, measure, side_view
from patient_jax.infer.fitting import RefineConfig
from patient_jax.infer.surfaces import SURFACES, grid_labels
from patient_jax.metrics import per_cover

__all__ = ["isocenter_errors", "run_study", "calibrate_rigs", "write_study_report", "PROTOCOLS", "PAPER_TABLE5",
           "RADIOGRAPHERS_MEDIAN"]

PROTOCOLS = ("abdomen", "thorax", "head")
PAPER_TABLE5 = {"abdomen": 5.3, "thorax": 7.5, "head": 8.1}  # mean error, mm (clinical CT, 40 patients)
RADIOGRAPHERS_MEDIAN = 13.2  # mm


def isocenter_errors(body: smpl.BodyModel, pred, truth: dict, tables, protocols=PROTOCOLS) -> dict:
    """`{protocol: {"error": [N] mm (|centre height - true|), "centre": [N] m, "true": [N] m}}`;
    `tables` one `TablePlane` per frame (the calibration), the truth on the true table."""
    out = {}
    for part in protocols:
        c_pred, c_true = [], []
        for i, tab in enumerate(tables):
            c_pred.append(float(measure(body, pred.vertices[i], pred.joints3d[i], tab, part).centre_height))
            tt = table_from_extrinsics(truth["R"][i], truth["t"][i])
            c_true.append(float(measure(body, truth["vertices"][i], truth["joints"][i], tt, part).centre_height))
        c_pred, c_true = np.array(c_pred), np.array(c_true)
        out[part] = {"error": 1000 * np.abs(c_pred - c_true), "centre": c_pred, "true": c_true}
    return out


def calibrate_rigs(root, lab: str, rows) -> dict:
    """`{subject: TablePlane}`: `table_plane` (RANSAC, keyed by the subject) on each rig's
    empty-table frame (`data_synth.slp_layout.empty_depth_path`, written by
    `write_slp(..., empty=True)`), for the subjects of `rows` that have one."""
    out = {}
    for s in sorted({r["subject"] for r in rows}):
        f = empty_depth_path(root, lab, s)
        if f.is_file():
            r0 = next(r for r in rows if r["subject"] == s)
            out[s] = table_plane(read_depth(f), r0["K"], key=jax.random.PRNGKey(s))
    return out


def _stats(err: np.ndarray) -> dict:
    return {"mean": float(np.mean(err)), "median": float(np.median(err)), "max": float(np.max(err)),
            "frames": int(len(err))}


def _frames(out: Path, data, patients: int, seed: int, progress: bool) -> tuple[Path, list[int], list[dict]]:
    """The study's frames: `patients` rendered into `out/slp` (or read from `data`)."""
    if patients < 1:
        raise ValueError(f"run_study: patients must be >= 1, got {patients}")
    subjects = list(range(1, patients + 1))
    if data is None:
        root = out / "slp"
        write_slp(root, smpl.load("open"), subjects, 1, seed=seed, lab="danaLab", progress=progress, empty=True)
    else:
        root = Path(data)
    rows = [r for r in load_frames(root, "danaLab", subjects) if r["subject"] in subjects]
    if not rows:
        raise FileNotFoundError(f"run_study: no frames of danaLab subjects {subjects} under {root}")
    return root, subjects, rows


def _calibration(root: Path, rows: list[dict]) -> tuple[dict, dict]:
    """Every rig calibrated (`calibrate_rigs`), and how far each plane is from the true table:
    `(tables by subject, {angle_deg_*, offset_mm_*})`."""
    calib = calibrate_rigs(root, "danaLab", rows)
    missing = sorted({r["subject"] for r in rows} - set(calib))
    if missing:
        raise FileNotFoundError(f"run_study: no empty-table frame for subjects {missing} under {root / 'danaLab'} "
                                f"(write the data with write_slp(..., empty=True))")
    err = []
    for s, tab in calib.items():
        r0 = next(r for r in rows if r["subject"] == s)
        tt = table_from_extrinsics(r0["depth_R"], r0["depth_t"])
        ang = np.degrees(np.arccos(np.clip(float(np.dot(tab.normal, tt.normal)), -1, 1)))
        # the plane's error where the patient lies: the offset along the normal at the table's centre
        centre_cam = -tt.R.T @ tt.t
        err.append((ang, 1000 * abs(float(tab.height(centre_cam)))))
    e = np.array(err)
    return calib, {"angle_deg_max": float(e[:, 0].max()), "offset_mm_max": float(e[:, 1].max()),
                   "angle_deg_mean": float(e[:, 0].mean()), "offset_mm_mean": float(e[:, 1].mean())}


def _write_frames_csv(path: Path, rows, me: dict, iso: dict, kept: dict) -> None:
    """`frames.csv`: per frame, each method's mesh errors and isocentering errors, refine's fit
    quality, hypothesis and cover thickness."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["subject", "frame", "cover", *[f"{m}_{k}" for m in me for k in me[m]],
                    *[f"{m}_{p}_mm" for m in iso for p in PROTOCOLS], "fit_quality", "hypothesis", "thickness_mm"])
        for i, r in enumerate(rows):
            w.writerow([r["subject"], r["frame"], COVERS[r["cover"]],
                        *[f"{v[i]:.1f}" for m in me for v in me[m].values()],
                        *[f"{iso[m][p]['error'][i]:.1f}" for m in iso for p in PROTOCOLS],
                        f"{kept['quality'][i]:.3f}", int(kept["hypothesis"][i]), f"{1000 * kept['thickness'][i]:.1f}"])


def _fit_summary(kept: dict, cover: np.ndarray, me: dict, poor: float) -> dict:
    """refine's fit quality per cover, how often it is poor, how it tracks the error, and the
    hypotheses chosen."""
    q, err = np.asarray(kept["quality"]), np.asarray(me["refine"]["abs_mpjpe"])
    out = {"quality_mean": float(q.mean()), "poor_fraction": float(np.mean(q < poor)), "poor_threshold": poor,
           "hypotheses": {str(int(k)): int(v) for k, v in zip(*np.unique(kept["hypothesis"], return_counts=True))},
           "spearman_quality_vs_abs_mpjpe": float(_spearman(q, err)) if len(q) > 2 else float("nan")}
    for i, c in enumerate(COVERS):
        if (cover == i).any():
            out[f"quality_{c}"] = float(q[cover == i].mean())
    if (q < poor).any():
        out["abs_mpjpe_poor"] = float(err[q < poor].mean())
    if (q >= poor).any():
        out["abs_mpjpe_good"] = float(err[q >= poor].mean())
    return out


def _spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _surface_accuracy(rows, pred, surface: np.ndarray, cfg: RefineConfig) -> dict:
    """The refine grid's classes against the frames' surface labels (where written): accuracy
    and each class's recall, per cover."""
    if not all("surface" in r for r in rows):
        return {}
    lab = np.stack([np.asarray(grid_labels(r["surface"], b, cfg.grid)).reshape(-1) for r, b in zip(rows, pred.box)])
    ok = lab == np.asarray(surface)
    out = {"mode": cfg.surfaces, "accuracy": float(ok.mean())}
    for i, s in enumerate(SURFACES):
        if (lab == i).any():
            out[f"recall_{s}"] = float(ok[lab == i].mean())
    cover = np.array([r["cover"] for r in rows])
    for i, c in enumerate(COVERS):
        if (cover == i).any():
            out[f"accuracy_{c}"] = float(ok[cover == i].mean())
    return out


def _write_views(folder: Path, body, rows, ref, truth: dict, tables, views: int, kept: dict) -> None:
    """Side views of the first `views` frames' refined meshes, per protocol, with the truth and
    the samples and contact refine used."""
    folder.mkdir(exist_ok=True)
    for i in range(min(views, len(rows))):
        r = rows[i]
        tt = table_from_extrinsics(truth["R"][i], truth["t"][i])
        for p in PROTOCOLS:
            res = measure(body, ref.vertices[i], ref.joints3d[i], tables[i], p)
            tru = measure(body, truth["vertices"][i], truth["joints"][i], tt, p)
            img = side_view(body, ref.vertices[i], ref.joints3d[i], tables[i], res, truth=tru,
                            samples=kept["samples"][i], surface=kept["surface"][i], contact=kept["contact"][i])
            cv2.imwrite(str(folder / f"s{r['subject']:03d}_{COVERS[r['cover']]}_{p}.png"), img)


def run_study(out, weights: str = "synthetic-small", patients: int = 40, seed: int = 5150, data=None,
              refine_config=None, batch: int = 8, progress: bool = True, views: int = 6) -> Path:
    """The Table-5 study on synthetic patients (module docstring); returns `OUT/REPORT.md`.
    `data`: an existing root written by `write_slp(..., empty=True)` instead of rendering."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = load_pretrained(weights)
    body = params.body
    root, subjects, rows = _frames(out, data, patients, seed, progress)
    truth = true_meshes(rows, body)
    calib, calib_err = _calibration(root, rows)
    save_calibration(calib[subjects[0]], out / "calibration_subject1.json")
    tables = [calib[r["subject"]] for r in rows]
    cover = np.array([r["cover"] for r in rows])
    t1 = time.perf_counter()
    pred = predict_all(params, rows, batch, progress, tables)  # the finder on the calibrated table
    t_pred = time.perf_counter() - t1
    t1 = time.perf_counter()
    ref, before, after, kept = refine_all(body, pred, rows, refine_config, tables, batch, progress,
                                          keep=("quality", "hypothesis", "samples", "surface", "contact", "thickness"))
    t_ref = time.perf_counter() - t1
    me = {m: mesh_errors(p.keypoints3d, p.betas, truth, body, p.joints3d) for m, p in (("predict", pred),
                                                                                        ("refine", ref))}
    mesh = {m: per_cover(v, cover) for m, v in me.items()}
    iso = {"predict": isocenter_errors(body, pred, truth, tables), "refine": isocenter_errors(body, ref, truth, tables)}
    table5 = {m: {p: {c: _stats(v["error"][cover == i]) for i, c in enumerate(COVERS)} | {"all": _stats(v["error"])}
                  for p, v in iso[m].items()} for m in iso}
    info = {"weights": str(weights), "patients": patients, "seed": seed if data is None else f"of {root}",
            "frames": len(rows), "predict_s": t_pred, "refine_s": t_ref, "wall_s": time.perf_counter() - t0,
            "calibration": calib_err, "loss_before": {k: float(np.mean(v)) for k, v in before.items()},
            "loss_after": {k: float(np.mean(v)) for k, v in after.items()}, "data": "synthetic",
            "fit": _fit_summary(kept, cover, me, POOR_FIT),
            "surfaces": _surface_accuracy(rows, pred, kept["surface"], refine_config or RefineConfig())}
    (out / "metrics.json").write_text(json.dumps({"info": info, "mesh": mesh, "table5": table5}, indent=2))
    _write_frames_csv(out / "frames.csv", rows, me, iso, kept)
    _write_views(out / "views", body, rows, ref, truth, tables, views, kept)
    return write_study_report(out, mesh, table5, info)


def write_study_report(out: Path, mesh: dict, table5: dict, info: dict) -> Path:
    """`OUT/REPORT.md` of `run_study`."""
    c = info["calibration"]
    L = ["# CT isocentering and depth refinement (synthetic data only)", "",
         "**Synthetic SLP-layout scenes (`data_synth`), not patients; the paper's figures are from 40 real CT "
         "patients.** Nothing here is validated clinically; this is not a medical device.", "",
         f"Weights `{info['weights']}`; {info['patients']} held-out synthetic patients (scene seed {info['seed']}), "
         f"one pose each under the three covers: {info['frames']} full frames. `predict` {info['predict_s']:.0f} s, "
         f"`refine` {info['refine_s']:.0f} s, wall {info['wall_s']:.0f} s.", "",
         f"Calibration: `table_plane` (RANSAC) on each rig's empty-table frame: normal within {c['angle_deg_max']:.2f} "
         f"deg (mean {c['angle_deg_mean']:.2f}), plane within {c['offset_mm_max']:.1f} mm (mean {c['offset_mm_mean']:.1f}) "
         "of the true table at its centre.", "",
         "## Isocentering: centre-height error, mm (the paper's Table 5)", ""]
    rows = []
    for p in PROTOCOLS:
        a, b = table5["predict"][p]["all"], table5["refine"][p]["all"]
        rows.append([p, PAPER_TABLE5[p], f"{a['mean']:.1f}", f"{a['median']:.1f}", f"{a['max']:.1f}",
                     f"**{b['mean']:.1f}**", f"{b['median']:.1f}", f"{b['max']:.1f}"])
    L += md_table(["protocol", "paper (CT, mean)", "predict mean", "median", "max", "predict + refine mean", "median",
                   "max"], rows)
    L += ["", f"Radiographers (paper's reference): {RADIOGRAPHERS_MEDIAN} mm median.", "",
          "Per cover (mean mm, predict -> predict + refine):", ""]
    L += md_table(["protocol", *COVERS],
                  [[p, *[f"{table5['predict'][p][c_]['mean']:.1f} -> {table5['refine'][p][c_]['mean']:.1f}"
                         for c_ in COVERS]] for p in PROTOCOLS])
    L += ["", "## The mesh, mm (14 keypoints; camera frame)", ""]
    rows = []
    for c_ in ("all", *COVERS):
        for m in ("predict", "refine"):
            r = mesh[m].get(c_)
            if r:
                rows.append([c_, r["frames"], m, *[f"{r[k]:.1f}" for k in ("abs_mpjpe", "mpjpe", "pa_mpjpe",
                                                                            "pve_t_sc", "transl_err")]])
    L += md_table(["cover", "frames", "method", "abs MPJPE", "root-aligned MPJPE", "PA-MPJPE", "PVE-T-SC",
                   "translation"], rows)
    L += ["", "Maxima per cover (mm, predict -> predict + refine):", ""]
    L += md_table(["protocol", *COVERS],
                  [[p, *[f"{table5['predict'][p][c_]['max']:.1f} -> {table5['refine'][p][c_]['max']:.1f}"
                         for c_ in COVERS]] for p in PROTOCOLS])
    fit = info.get("fit") or {}
    if fit:
        L += ["", f"Refine's fit quality: mean {fit['quality_mean']:.2f} (" + ", ".join(
            f"{c_} {fit.get('quality_' + c_, float('nan')):.2f}" for c_ in COVERS) + f"); below {fit['poor_threshold']} "
            f"(warned) on {100 * fit['poor_fraction']:.0f}% of the frames; Spearman correlation with the refined "
            f"absolute MPJPE {fit['spearman_quality_vs_abs_mpjpe']:.2f}. Hypotheses chosen (0 = predict's): "
            + ", ".join(f"{k}: {v}" for k, v in fit["hypotheses"].items()) + "."]
    su = info.get("surfaces") or {}
    if su:
        L += ["", f"What the samples see (refine's `surfaces={su['mode']}` against the scenes' labels on its grid): "
              f"accuracy {100 * su['accuracy']:.1f}%; recall " + ", ".join(
                  f"{s_} {100 * su['recall_' + s_]:.1f}%" for s_ in SURFACES if 'recall_' + s_ in su) + "."]
    lb, la = info["loss_before"], info["loss_after"]
    L += ["", "Refine's loss terms, mean before -> after: " + ", ".join(f"{k} {lb[k]:.3g} -> {la[k]:.3g}" for k in lb),
          "", "Definitions: `patient_jax/clinical/isocentering.py` (parts, thickness, centre = half the part's top "
          "height above the table) and `patient_jax/clinical/study.py`. Every frame: `frames.csv`; side views: "
          "`views/`.", ""]
    return write_markdown(out / "REPORT.md", L)
