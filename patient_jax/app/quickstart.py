"""`patient-jax quickstart`: the whole system on a fresh machine, end to end, on synthetic data.

1. (`train=True` only) the whole pipeline at a tiny scale, with the training tasks:
   synthetic SLP data, SimSiam, both detectors, the fusion score, the mesh regressor, and
   `bundle_runs` of them (`OUT/train/`); its weights are then the ones evaluated.
2. A fresh held-out synthetic SLP set (`OUT/slp/`: danaLab test-split subjects, a scene
   seed the training data never used, every frame under the three covers).
3. `predict` on every frame (full frames: no ground-truth box).
4. `refine` (the depth fit, `patient_jax.infer.fitting`) on every frame, and CT isocentering
   (`patient_jax.clinical.isocentering`) with each rig calibrated on its empty-table frame.
5. The metrics against the scenes' ground truth (`patient_jax.metrics`), per cover: 2D
   MPJPE (px) and PCK@0.3 of the RGB, depth and fused keypoints; the mesh's PA-MPJPE, its
   MPJPE with the pelvis aligned, and its absolute 3D error in the camera frame (how far
   the placed mesh is from the patient), PVE-T-SC; the fusion score.
6. `OUT/REPORT.md` (the tables), `metrics.json`, `predictions.csv`, a contact sheet of
   overlays per cover (`sheet_<cover>.png`) and the first frames' meshes (`meshes/`).

Letters: N frames, K = 14 keypoints.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

import smpl
from data_synth.slp import write_slp
from data_synth.slp_layout import COVERS, parse_subjects
from patient_jax.app.frame import overlay
from patient_jax.clinical.study import PROTOCOLS, calibrate_rigs, isocenter_errors
from patient_jax.data.frames import load_frames, stack_rows
from patient_jax.evaluate.frames import evaluate_predictions
from patient_jax.evaluate.meshes import mesh_errors, true_meshes
from patient_jax.evaluate.report import write_markdown
from patient_jax.infer.batching import predict_all, refine_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.runs import bundle_runs
from patient_jax.metrics import per_cover
from patient_jax.viz import tile

__all__ = ["run_quickstart", "train_tiny", "write_quickstart_report"]


def _run(cmd: list[str], log: Path, cwd: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write("\n=== " + " ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.run(cmd, cwd=cwd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc:
        tail = "\n".join(log.read_text().splitlines()[-20:])
        raise RuntimeError(f"quickstart --train: `{' '.join(cmd)}` failed (exit {rc}); the end of {log}:\n{tail}")


def train_tiny(out: Path, progress: bool = True) -> Path:
    """The whole training pipeline at a tiny scale (the tasks' `smoke` configs, run longer,
    on 4 training, 2 validation and 2 test subjects), each stage a subprocess of the installed package
    (`python -m patient_jax.train <task>`): about 6 minutes on 2 cores. Returns the bundle."""
    out = Path(out).absolute()
    slp, runs, logs = out / "slp", out / "runs", out / "logs"
    py = [sys.executable]
    data = ["--set", f"data_root={slp}"]
    kp = ["--set", "loss=softmax", "--set", "steps=150", "--set", "eval_every=75", "--set", "checkpoint_every=75"]
    task = lambda name, wd: [*py, "-m", "patient_jax.train", name, "--config", "smoke", "--workdir",  # noqa: E731
                             str(runs / wd), "--no-progress"]
    steps = [
        ("data", [*py, "-m", "patient_jax.app.cli", "synth-slp", "--out", str(slp), "--subjects", "1-4,81-82,91-92",
                  "--frames", "3", "--sheet-subjects", "2"]),
        ("simsiam", [*task("simsiam", "simsiam"), *data, "--set", "steps=40"]),
        ("depth", [*task("keypoints", "depth"), *data, "--set", "modality=depth", "--set", f"init={runs / 'simsiam'}",
                   *kp]),
        ("rgb", [*task("keypoints", "rgb"), *data, "--set", "modality=rgb", *kp]),
        ("fusion", [*task("fusion", "fusion"), "--set", f"rgb_run={runs / 'rgb'}", "--set",
                    f"depth_run={runs / 'depth'}", "--set", "steps=60"]),
        ("regressor", [*task("regressor", "regressor"), "--set", "steps=60", "--set", "body_model=open"]),
    ]
    times = {}
    for name, cmd in tqdm(steps, desc="quickstart --train", unit="step", disable=not progress):
        t0 = time.perf_counter()
        _run(cmd, logs / f"{name}.log", out)
        times[name] = time.perf_counter() - t0
    bundle = bundle_runs(runs / "rgb", runs / "depth", runs / "fusion", runs / "regressor", out / "bundle.npz")
    (out / "timings.json").write_text(json.dumps({"steps_s": times, "commands": {n: " ".join(c) for n, c in steps}},
                                                 indent=2))
    return bundle


def _sheet(rows, pred, faces, idx, cols: int = 4, width: int = 420) -> np.ndarray:
    """A contact sheet of the frames `idx`: each `overlay`, `width` px wide, `cols` a row."""
    tiles = []
    for i in idx:
        t = overlay(rows[i]["rgbd"], jax.tree.map(lambda a: a[i], pred), faces, rows[i]["K"])
        tiles.append(cv2.resize(t, (width, int(round(t.shape[0] * width / t.shape[1]))), interpolation=cv2.INTER_AREA))
    return tile(tiles, cols, fill=0)


def write_quickstart_report(out: Path, res: dict, info: dict, clinical: dict | None = None) -> Path:
    """`OUT/REPORT.md` of the quickstart."""
    lines = ["# patient-jax quickstart (synthetic data only)", "",
             "**Synthetic SLP-layout scenes rendered by `patient-jax synth-slp`, not patients.** These weights "
             "were trained on synthetic data only, have never been validated on real patients, and are not a "
             "medical device.", "",
             f"Weights: `{info['weights']}`. Held-out set: {info['lab']} subjects {info['subjects']} x {info['frames']} "
             f"poses x 3 covers = {info['n']} full frames, scene seed {info['seed']}; `predict` found each patient "
             f"itself (no ground-truth box). Wall time {info['wall_s']:.0f} s (predict {info['predict_s']:.1f} s "
             f"with its compile).", "",
             "## 2D keypoints (depth-frame px over all 14 joints; PCK@0.3 of the torso, %, over all 14 "
             "joints and over the paper's Table 4 subset, the 12 limb joints)", "",
             "| cover | frames | RGB px | D px | RGBD px | RGB PCK (14) | D PCK (14) | RGBD PCK (14) | RGBD PCK (12) "
             "| mean score P(RGB) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c, r in res.items():
        lines.append(f"| {c} | {r['frames']} | {r['RGB mpjpe_px']:.1f} | {r['D mpjpe_px']:.1f} | "
                     f"{r['RGBD mpjpe_px']:.1f} | {r['RGB pck03_%']:.1f} | {r['D pck03_%']:.1f} | "
                     f"{r['RGBD pck03_%']:.1f} | {r['RGBD pck03_12_%']:.1f} | {r['score']:.2f} |")
    if "PA-MPJPE mm" in res["all"]:
        lines += ["", "## The mesh (mm; 14 keypoints)", "",
                  "| cover | PA-MPJPE | MPJPE (hips aligned) | placed MPJPE (camera frame) | PVE-T-SC |",
                  "|---|---|---|---|---|"]
        for c, r in res.items():
            lines.append(f"| {c} | {r['PA-MPJPE mm']:.1f} | {r['MPJPE mm (hips aligned)']:.1f} | "
                         f"{r['placed MPJPE mm (camera frame)']:.1f} | {r['PVE-T-SC mm']:.1f} |")
    if clinical:
        lines += ["", f"## Depth refinement (`refine`, {clinical['refine_s']:.0f} s with its compile), mm", "",
                  "| cover | method | abs MPJPE (camera frame) | root-aligned MPJPE | PA-MPJPE | translation |",
                  "|---|---|---|---|---|---|"]
        for c in res:
            for m in ("predict", "refine"):
                r = clinical["mesh"][m].get(c)
                if r:
                    lines.append(f"| {c} | {m} | {r['abs_mpjpe']:.1f} | {r['mpjpe']:.1f} | {r['pa_mpjpe']:.1f} | "
                                 f"{r['transl_err']:.1f} |")
        if "isocenter_mm" in clinical:
            iso = clinical["isocenter_mm"]
            lines += ["", "## CT isocentering: mean centre-height error, mm (the table calibrated on each rig's empty-table "
                      "frame; the paper: 5.3 / 7.5 / 8.1 on real CT patients)", "",
                      "| method | " + " | ".join(iso["predict"]) + " |", "|---|" + "---|" * len(iso["predict"])]
            for m in ("predict", "refine"):
                lines.append(f"| {m} | " + " | ".join(f"{v:.1f}" for v in iso[m].values()) + " |")
    lines += ["", "Pictures: `sheet_<cover>.png` (per frame: RGB with the RGB (blue), depth (orange) and fused (red) "
              "keypoints; depth with the placed mesh, the fused keypoints and the detector's box). Meshes: "
              "`meshes/*.ply` (camera coordinates, metres). Every number: `metrics.json`; every frame: "
              "`predictions.csv`.", ""]
    return write_markdown(out / "REPORT.md", lines)


def run_quickstart(out, weights: str = "synthetic-small", subjects="91-94", frames: int = 2, seed: int = 2026,
                   train: bool = False, batch: int = 8, lab: str = "danaLab", meshes: int = 3,
                   progress: bool = True, data=None, refine: bool = True) -> Path:
    """The quickstart (module docstring); returns `OUT/REPORT.md`. `data`: an existing
    SLP-layout root to evaluate on instead of rendering (its `subjects`, every frame)."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(subjects, str):
        subjects = parse_subjects(subjects)
    subjects = [int(s) for s in subjects]
    if frames < 1 or batch < 1:
        raise ValueError(f"quickstart: frames and batch must be >= 1, got {frames} and {batch}")
    if train:
        weights = str(train_tiny(out / "train", progress))
    params = load_pretrained(weights)
    body = params.body
    if data is None:
        slp = out / "slp"
        write_slp(slp, smpl.load("open"), subjects, frames, seed=seed, lab=lab, progress=progress, empty=True)
    else:
        slp = Path(data)
        if not (slp / lab).is_dir():
            raise FileNotFoundError(f"quickstart --data: no {lab}/ under {slp}")
    rows = [r for r in load_frames(slp, lab, subjects) if r["subject"] in subjects]
    if not rows:
        raise FileNotFoundError(f"quickstart: no frames of {lab} subjects {subjects} under {slp}")
    t1 = time.perf_counter()
    pred = predict_all(params, rows, batch, progress)
    t_pred = time.perf_counter() - t1
    res = evaluate_predictions(pred, rows, body)
    clinical = _clinical(params, pred, rows, slp, lab, batch, progress) if refine else None
    faces = np.asarray(body.faces)
    cover = np.array([r["cover"] for r in rows])
    for i, c in enumerate(COVERS):
        idx = np.flatnonzero(cover == i)[:8]
        if len(idx):
            cv2.imwrite(str(out / f"sheet_{c}.png"), _sheet(rows, pred, faces, idx))
    (out / "meshes").mkdir(exist_ok=True)
    for i in range(min(meshes, len(rows))):
        r = rows[i]
        smpl.save_mesh(out / "meshes" / f"s{r['subject']:03d}_f{r['frame']}_{COVERS[r['cover']]}.ply",
                       pred.vertices[i], body)
    with open(out / "predictions.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["subject", "frame", "cover", "score", "presence", "rgbd_mpjpe_px", "transl_x", "transl_y",
                    "transl_z"])
        err = np.mean(np.linalg.norm(pred.keypoints - stack_rows(rows, "joints"), axis=-1), -1)
        for i, r in enumerate(rows):
            w.writerow([r["subject"], r["frame"], COVERS[r["cover"]], f"{pred.score[i]:.3f}",
                        f"{pred.presence[i]:.3f}", f"{err[i]:.2f}", *[f"{v:.4f}" for v in pred.transl[i]]])
    if data is not None:
        frames, seed = len({(r["subject"], r["frame"]) for r in rows}) // len(subjects), f"of {slp}"
    info = {"weights": str(weights), "subjects": subjects, "frames": frames, "seed": seed, "n": len(rows), "lab": lab,
            "predict_s": t_pred, "wall_s": time.perf_counter() - t0, "data": "synthetic"}
    (out / "metrics.json").write_text(json.dumps({"info": info, "results": res, "clinical": clinical}, indent=2))
    return write_quickstart_report(out, res, info, clinical)


def _clinical(params, pred, rows, slp: Path, lab: str, batch: int, progress: bool) -> dict | None:
    """`refine` on every frame, and the isocentering errors where the rigs have empty-table
    frames (`write_slp(..., empty=True)`); None without 3D truth."""
    if not all("pose" in r for r in rows):
        return None
    body = params.body
    tables = calibrate_rigs(slp, lab, rows)
    tabs = [tables[r["subject"]] for r in rows] if len(tables) == len({r["subject"] for r in rows}) else None
    t0 = time.perf_counter()
    ref, _, _ = refine_all(body, pred, rows, None, tabs, batch, progress)
    t_ref = time.perf_counter() - t0
    truth = true_meshes(rows, body)
    cover = np.array([r["cover"] for r in rows])
    out = {"refine_s": t_ref, "mesh": {m: per_cover(mesh_errors(p.keypoints3d, p.betas, truth, body, p.joints3d), cover)
                                       for m, p in (("predict", pred), ("refine", ref))}}
    if tabs is not None:
        out["isocenter_mm"] = {m: {p: float(np.mean(v["error"])) for p, v in isocenter_errors(body, p_, truth, tabs,
                                                                                           PROTOCOLS).items()}
                               for m, p_ in (("predict", pred), ("refine", ref))}
    return out
