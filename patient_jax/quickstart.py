"""`patient-jax quickstart`: the whole system on a fresh machine, end to end, on synthetic data.

1. (`train=True` only) the whole pipeline at a tiny scale, with the experiment scripts:
   synthetic SLP data, SimSiam, both detectors, the fusion score, the mesh regressor, and
   `bundle_runs` of them (`OUT/train/`); its weights are then the ones evaluated.
2. A fresh held-out synthetic SLP set (`OUT/slp/`: danaLab test-split subjects, a scene
   seed the training data never used, every frame under the three covers).
3. `predict` on every frame (full frames: no ground-truth box).
4. `refine` (the depth fit, `patient_jax.fitting`) on every frame, and CT isocentering
   (`patient_jax.isocenter`) with each rig calibrated on its empty-table frame.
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

import numpy as np

__all__ = ["run_quickstart", "evaluate_predictions", "train_tiny"]

ROOT = Path(__file__).resolve().parent.parent
COVERS = ("uncover", "cover1", "cover2")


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
    """The whole training pipeline at a tiny scale (the scripts' `smoke` configs, run longer,
    on 4 training and 2 test subjects): about 6 minutes on 2 cores. Returns the bundle."""
    from tqdm import tqdm

    found = [d for d in (ROOT, Path.cwd()) if (d / "experiments" / "train_keypoints.py").is_file()]
    if not found:
        raise FileNotFoundError(f"quickstart --train needs the repository's experiments/ folder (not in {ROOT} nor "
                                f"{Path.cwd()}); run it from the root of a clone")
    ex = found[0] / "experiments"
    out = Path(out).absolute()
    slp, runs, logs = out / "slp", out / "runs", out / "logs"
    py = [sys.executable]
    data = ["--set", f"data_root={slp}"]
    kp = ["--set", "loss=softmax", "--set", "steps=150", "--set", "eval_every=75", "--set", "checkpoint_every=75"]
    steps = [
        ("data", [*py, "-m", "patient_jax.cli", "synth-slp", "--out", str(slp), "--subjects", "1-4,91-92",
                  "--frames", "3", "--sheet-subjects", "2"]),
        ("simsiam", [*py, str(ex / "pretrain_simsiam.py"), "--config", "smoke", "--workdir", str(runs / "simsiam"),
                     "--no-progress", *data, "--set", "steps=40"]),
        ("depth", [*py, str(ex / "train_keypoints.py"), "--config", "smoke", "--workdir", str(runs / "depth"),
                   "--no-progress", *data, "--set", "modality=depth", "--set", f"init={runs / 'simsiam'}", *kp]),
        ("rgb", [*py, str(ex / "train_keypoints.py"), "--config", "smoke", "--workdir", str(runs / "rgb"),
                 "--no-progress", *data, "--set", "modality=rgb", *kp]),
        ("fusion", [*py, str(ex / "train_fusion.py"), "--config", "smoke", "--workdir", str(runs / "fusion"),
                    "--no-progress", "--set", f"rgb_run={runs / 'rgb'}", "--set", f"depth_run={runs / 'depth'}",
                    "--set", "steps=60"]),
        ("regressor", [*py, str(ex / "train_regressor.py"), "--config", "smoke", "--workdir",
                       str(runs / "regressor"), "--no-progress", "--set", "steps=60", "--set", "body_model=open"]),
    ]
    times = {}
    for name, cmd in tqdm(steps, desc="quickstart --train", unit="step", disable=not progress):
        t0 = time.perf_counter()
        _run(cmd, logs / f"{name}.log", ex.parent)
        times[name] = time.perf_counter() - t0
    from patient_jax.inference import bundle_runs

    bundle = bundle_runs(runs / "rgb", runs / "depth", runs / "fusion", runs / "regressor", out / "bundle.npz")
    (out / "timings.json").write_text(json.dumps({"steps_s": times, "commands": {n: " ".join(c) for n, c in steps}},
                                                 indent=2))
    return bundle


def _frames(root: Path, lab: str, subjects=None):
    from patient_jax.datasets import SLPDataset
    from patient_jax.inference import SLP_DEPTH_K

    ds = SLPDataset(root, split="all", lab=lab, subjects=subjects)
    rows = []
    for i in range(len(ds)):
        e = ds[i]
        ext = e.get("extras") or {}
        K = np.asarray(ext.get("depth_K", SLP_DEPTH_K), np.float32)
        row = {"rgbd": np.concatenate([e["rgb"].astype(np.float32) / 255.0, e["depth"][..., None]], -1),
               "K": K, "joints": e["joints"], "cover": COVERS.index(e["cover"]), "subject": e["subject"],
               "frame": e["frame"]}
        if "keypoints3d" in ext:
            R, t = ext["depth_R"], ext["depth_t"]
            row["keypoints3d"] = (ext["keypoints3d"] @ R.T + t).astype(np.float32)
            row["betas"] = np.asarray(ext["betas"], np.float32)
            for k in ("pose", "transl", "depth_R", "depth_t"):
                if k in ext:
                    row[k] = np.asarray(ext[k], np.float32)
        rows.append(row)
    return rows


def predict_all(params, rows, batch: int = 8, progress: bool = True) -> dict:
    """`predict` over `rows` in batches of `batch` (the last one padded: one compile)."""
    import jax
    from tqdm import tqdm

    from patient_jax.inference import predict

    outs = []
    for i in tqdm(range(0, len(rows), batch), desc="predict", unit="batch", disable=not progress):
        part = rows[i:i + batch]
        m = len(part)
        part = part + [part[-1]] * (batch - m)
        x = np.stack([r["rgbd"] for r in part])
        K = np.stack([r["K"] for r in part])
        p = jax.device_get(predict(params, x, K))
        outs.append(jax.tree.map(lambda a: np.asarray(a)[:m], p))
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def evaluate_predictions(pred, rows, body) -> dict:
    """Per cover ("all", "uncover", ...): 2D MPJPE px and PCK@0.3 % of RGB, D and RGBD; the
    mesh's PA-MPJPE, pelvis-aligned MPJPE and absolute (camera-frame) MPJPE in mm, and PVE-T-SC
    (mm) when the rows carry 3D truth; the mean fusion score."""
    import jax.numpy as jnp

    from patient_jax.metrics import mpjpe_2d, mpjpe_3d, pa_mpjpe, pck, pve_t_sc

    gt = np.stack([r["joints"] for r in rows])
    cover = np.array([r["cover"] for r in rows])
    per = {}
    for name, kp in (("RGB", pred.keypoints_rgb), ("D", pred.keypoints_depth), ("RGBD", pred.keypoints)):
        per[f"{name} mpjpe_px"] = np.asarray(mpjpe_2d(kp, gt))
        per[f"{name} pck03_%"] = 100 * np.asarray(jnp.mean(pck(kp, gt, threshold=0.3), -1))
    if all("keypoints3d" in r for r in rows):
        kp3 = np.stack([r["keypoints3d"] for r in rows])
        betas = np.stack([r["betas"] for r in rows])
        per["PA-MPJPE mm"] = 1000 * np.asarray(pa_mpjpe(pred.keypoints3d, kp3))
        per["MPJPE mm (hips aligned)"] = 1000 * np.asarray(mpjpe_3d(pred.keypoints3d, kp3))
        per["placed MPJPE mm (camera frame)"] = 1000 * np.mean(np.linalg.norm(pred.keypoints3d - kp3, axis=-1), -1)
        S = min(betas.shape[-1], pred.betas.shape[-1])
        per["PVE-T-SC mm"] = 1000 * np.asarray(pve_t_sc(body, pred.betas[:, :S], betas[:, :S]))
    per["score"] = np.asarray(pred.score)
    res = {}
    for c, sel in (("all", np.ones(len(rows), bool)), *[(n, cover == i) for i, n in enumerate(COVERS)]):
        if sel.any():
            res[c] = {k: float(np.mean(v[sel])) for k, v in per.items()}
            res[c]["frames"] = int(sel.sum())
    return res


def _sheet(rows, pred, faces, idx, cols: int = 4, width: int = 420):
    import cv2
    import jax

    from patient_jax.frames import overlay

    tiles = []
    for i in idx:
        p = jax.tree.map(lambda a: a[i], pred)
        t = overlay(rows[i]["rgbd"], p, faces, rows[i]["K"])
        t = cv2.resize(t, (width, int(round(t.shape[0] * width / t.shape[1]))), interpolation=cv2.INTER_AREA)
        tiles.append(t)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    return np.concatenate([np.concatenate(tiles[r:r + cols], 1) for r in range(0, len(tiles), cols)], 0)


def write_report(out: Path, res: dict, info: dict, clinical: dict | None = None) -> Path:
    lines = ["# patient-jax quickstart (synthetic data only)", "",
             "**Synthetic SLP-layout scenes rendered by `patient-jax synth-slp`, not patients.** These weights "
             "were trained on synthetic data only, have never been validated on real patients, and are not a "
             "medical device.", "",
             f"Weights: `{info['weights']}`. Held-out set: {info['lab']} subjects {info['subjects']} x {info['frames']} "
             f"poses x 3 covers = {info['n']} full frames, scene seed {info['seed']}; `predict` found each patient "
             f"itself (no ground-truth box). Wall time {info['wall_s']:.0f} s (predict {info['predict_s']:.1f} s "
             f"with its compile).", "",
             "## 2D keypoints (depth-frame px; PCK@0.3 of the torso, %)", "",
             "| cover | frames | RGB px | D px | RGBD px | RGB PCK | D PCK | RGBD PCK | mean score P(RGB) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c, r in res.items():
        lines.append(f"| {c} | {r['frames']} | {r['RGB mpjpe_px']:.1f} | {r['D mpjpe_px']:.1f} | "
                     f"{r['RGBD mpjpe_px']:.1f} | {r['RGB pck03_%']:.1f} | {r['D pck03_%']:.1f} | "
                     f"{r['RGBD pck03_%']:.1f} | {r['score']:.2f} |")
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
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path


def run_quickstart(out, weights: str = "synthetic-small", subjects="91-94", frames: int = 2, seed: int = 2026,
                   train: bool = False, batch: int = 8, lab: str = "danaLab", meshes: int = 3,
                   progress: bool = True, data=None, refine: bool = True) -> Path:
    """The quickstart (module docstring); returns `OUT/REPORT.md`. `data`: an existing
    SLP-layout root to evaluate on instead of rendering (its `subjects`, every frame)."""
    import cv2

    import smpl
    from data_synth.slp import write_slp
    from patient_jax.inference import load_pretrained

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(subjects, str):
        from patient_jax.cli import parse_subjects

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
    rows = [r for r in _frames(slp, lab, subjects) if r["subject"] in subjects]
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
        err = np.mean(np.linalg.norm(pred.keypoints - np.stack([r["joints"] for r in rows]), axis=-1), -1)
        for i, r in enumerate(rows):
            w.writerow([r["subject"], r["frame"], COVERS[r["cover"]], f"{pred.score[i]:.3f}",
                        f"{pred.presence[i]:.3f}", f"{err[i]:.2f}", *[f"{v:.4f}" for v in pred.transl[i]]])
    if data is not None:
        frames, seed = len({(r["subject"], r["frame"]) for r in rows}) // len(subjects), f"of {slp}"
    info = {"weights": str(weights), "subjects": subjects, "frames": frames, "seed": seed, "n": len(rows), "lab": lab,
            "predict_s": t_pred, "wall_s": time.perf_counter() - t0, "data": "synthetic"}
    (out / "metrics.json").write_text(json.dumps({"info": info, "results": res, "clinical": clinical}, indent=2))
    return write_report(out, res, info, clinical)


def _clinical(params, pred, rows, slp: Path, lab: str, batch: int, progress: bool) -> dict | None:
    """`refine` on every frame, and the isocentering errors where the rigs have empty-table
    frames (`write_slp(..., empty=True)`); None without 3D truth."""
    from patient_jax.clinical import (PROTOCOLS, calibrate_rigs, isocenter_errors, mesh_errors, refine_all, summarise,
                                      true_meshes)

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
    out = {"refine_s": t_ref, "mesh": {"predict": summarise(mesh_errors(pred, truth, body), cover),
                                       "refine": summarise(mesh_errors(ref, truth, body), cover)}}
    if tabs is not None:
        out["isocenter_mm"] = {m: {p: float(np.mean(v["error"])) for p, v in isocenter_errors(body, p_, truth, tabs,
                                                                                           PROTOCOLS).items()}
                               for m, p_ in (("predict", pred), ("refine", ref))}
    return out
