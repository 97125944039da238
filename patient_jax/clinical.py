"""The clinical evaluations on synthetic data: `refine` per cover, and CT isocentering as the
paper's Table 5.

Letters: N frames, K = 14 keypoints, V vertices, J joints.

- `true_meshes(rows, body)`: the scenes' true meshes in the depth camera's frame.
- `mesh_errors(pred, truth, body)`: per frame, mm: absolute 3D MPJPE (camera frame),
  root-aligned MPJPE (the hips' centre aligned), PA-MPJPE, PVE-T-SC, and the translation's
  error (the pelvis joint's position).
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

import jax
import jax.numpy as jnp
import numpy as np

import smpl

__all__ = ["true_meshes", "mesh_errors", "isocenter_errors", "summarise", "refine_all", "run_study", "calibrate_rigs", "PROTOCOLS",
           "PAPER_TABLE5", "RADIOGRAPHERS_MEDIAN"]

PROTOCOLS = ("abdomen", "thorax", "head")
PAPER_TABLE5 = {"abdomen": 5.3, "thorax": 7.5, "head": 8.1}  # mean error, mm (clinical CT, 40 patients)
RADIOGRAPHERS_MEDIAN = 13.2  # mm
COVERS = ("uncover", "cover1", "cover2")


def true_meshes(rows, body: smpl.BodyModel) -> dict:
    """`rows` (`quickstart._frames`, with synth.npz's pose, transl, betas and cameras) ->
    `vertices [N, V, 3]`, `joints [N, J, 3]`, `keypoints3d [N, K, 3]` in the depth camera's
    frame, `betas [N, S]`, and the true table `R [N, 3, 3]`, `t [N, 3]` (table -> camera)."""
    need = ("pose", "transl", "betas", "depth_R", "depth_t")
    missing = sorted({k for r in rows for k in need if k not in r})
    if missing:
        raise ValueError(f"the frames lack the ground truth {missing} (synthetic synth.npz extras)")
    pose = jnp.asarray(np.stack([r["pose"] for r in rows]))
    transl = jnp.asarray(np.stack([r["transl"] for r in rows]))
    betas = jnp.asarray(np.stack([r["betas"] for r in rows]))
    R = np.stack([r["depth_R"] for r in rows]).astype(np.float32)
    t = np.stack([r["depth_t"] for r in rows]).astype(np.float32)
    o = smpl.forward(body, betas, pose, transl)
    kp = smpl.keypoints(body, o)

    def cam(x):
        return np.einsum("nij,n...j->n...i", R, np.asarray(x)) + t[:, None, :]

    return {"vertices": cam(o.vertices), "joints": cam(o.joints), "keypoints3d": cam(kp), "betas": np.asarray(betas),
            "R": R, "t": t}


def mesh_errors(pred, truth: dict, body: smpl.BodyModel) -> dict:
    """Per frame, mm: `abs_mpjpe` (14 keypoints, camera frame), `mpjpe` (root-aligned: the
    hips' centre), `pa_mpjpe`, `pve_t_sc`, `transl_err` (the pelvis joint)."""
    from patient_jax.metrics import mpjpe_3d, pa_mpjpe, pve_t_sc

    kp, kt = np.asarray(pred.keypoints3d), truth["keypoints3d"]
    S = min(truth["betas"].shape[-1], np.shape(pred.betas)[-1])
    return {
        "abs_mpjpe": 1000 * np.linalg.norm(kp - kt, axis=-1).mean(-1),
        "mpjpe": 1000 * np.asarray(mpjpe_3d(kp, kt)),
        "pa_mpjpe": 1000 * np.asarray(pa_mpjpe(kp, kt)),
        "pve_t_sc": 1000 * np.asarray(pve_t_sc(body, np.asarray(pred.betas)[:, :S], truth["betas"][:, :S])),
        "transl_err": 1000 * np.linalg.norm(np.asarray(pred.joints3d)[:, 0] - truth["joints"][:, 0], axis=-1),
    }


def isocenter_errors(body: smpl.BodyModel, pred, truth: dict, tables, protocols=PROTOCOLS) -> dict:
    """`{protocol: {"error": [N] mm (|centre height - true|), "centre": [N] m, "true": [N] m}}`;
    `tables` one `TablePlane` per frame (the calibration), the truth on the true table."""
    from patient_jax.isocenter import measure, table_from_extrinsics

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


def summarise(values: dict, cover: np.ndarray) -> dict:
    """`{name: [N]}` -> `{cover or "all": {name: mean}}` (and `frames`)."""
    res = {}
    for c, sel in (("all", np.ones(len(cover), bool)), *[(n, cover == i) for i, n in enumerate(COVERS)]):
        if sel.any():
            res[c] = {k: float(np.mean(np.asarray(v)[sel])) for k, v in values.items()}
            res[c]["frames"] = int(sel.sum())
    return res


def refine_all(body, pred, rows, config=None, tables=None, batch: int = 8, progress: bool = True):
    """`refine` over `rows` in batches of `batch` (the last padded: one compile); `tables` (one
    per row) for the table term, else each frame's own fit. Returns (refined, before, after):
    the refined predictions and the loss terms `{name: [N]}`."""
    from tqdm import tqdm

    from patient_jax.fitting import RefineConfig, refine
    from patient_jax.inference import Prediction

    config = RefineConfig() if config is None else config
    outs, bef, aft = [], [], []
    for i in tqdm(range(0, len(rows), batch), desc="refine", unit="batch", disable=not progress):
        idx = list(range(i, min(i + batch, len(rows))))
        m = len(idx)
        idx = idx + [idx[-1]] * (batch - m)
        p = Prediction(**{k: np.asarray(getattr(pred, k))[idx] for k in Prediction.__dataclass_fields__})
        x = np.stack([rows[j]["rgbd"] for j in idx])
        K = np.stack([rows[j]["K"] for j in idx])
        r, aux = refine(body, p, x, K, config, None if tables is None else [tables[j] for j in idx])
        r, aux = jax.device_get((r, aux))
        outs.append(jax.tree.map(lambda a: np.asarray(a)[:m], r))
        bef.append({k: np.asarray(v)[:m] for k, v in aux["before"].items()})
        aft.append({k: np.asarray(v)[:m] for k, v in aux["after"].items()})
    cat = lambda *a: np.concatenate(a)  # noqa: E731
    return jax.tree.map(cat, *outs), jax.tree.map(cat, *bef), jax.tree.map(cat, *aft)


def calibrate_rigs(root, lab: str, rows) -> dict:
    """`{subject: TablePlane}`: `table_plane` (RANSAC, keyed by the subject) on each rig's
    empty-table frame (`{root}/{lab}/{subject:05d}/depthRaw/empty/000001.npy`, written by
    `write_slp(..., empty=True)`), for the subjects of `rows` that have one."""
    from patient_jax.frames import read_depth
    from patient_jax.isocenter import table_plane

    out = {}
    for s in sorted({r["subject"] for r in rows}):
        f = Path(root) / lab / f"{s:05d}" / "depthRaw" / "empty" / f"{1:06d}.npy"
        if f.is_file():
            r0 = next(r for r in rows if r["subject"] == s)
            out[s] = table_plane(read_depth(f), r0["K"], key=jax.random.PRNGKey(s))
    return out


def _stats(err: np.ndarray) -> dict:
    return {"mean": float(np.mean(err)), "median": float(np.median(err)), "max": float(np.max(err)),
            "frames": int(len(err))}


def run_study(out, weights: str = "synthetic-small", patients: int = 40, seed: int = 5150, data=None,
              refine_config=None, batch: int = 8, progress: bool = True, views: int = 6) -> Path:
    """The Table-5 study on synthetic patients (module docstring); returns `OUT/REPORT.md`.
    `data`: an existing root written by `write_slp(..., empty=True)` instead of rendering."""
    import cv2

    from data_synth.slp import write_slp
    from patient_jax.inference import load_pretrained
    from patient_jax.isocenter import measure, save_calibration, side_view, table_from_extrinsics
    from patient_jax.quickstart import _frames, predict_all

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if patients < 1:
        raise ValueError(f"run_study: patients must be >= 1, got {patients}")
    params = load_pretrained(weights)
    body = params.body
    lab = "danaLab"
    subjects = list(range(1, patients + 1))
    if data is None:
        root = out / "slp"
        write_slp(root, smpl.load("open"), subjects, 1, seed=seed, lab=lab, progress=progress, empty=True)
    else:
        root = Path(data)
    rows = [r for r in _frames(root, lab, subjects) if r["subject"] in subjects]
    if not rows:
        raise FileNotFoundError(f"run_study: no frames of {lab} subjects {subjects} under {root}")
    truth = true_meshes(rows, body)
    calib = calibrate_rigs(root, lab, rows)
    missing = sorted({r["subject"] for r in rows} - set(calib))
    if missing:
        raise FileNotFoundError(f"run_study: no empty-table frame for subjects {missing} under {root / lab} (write "
                                f"the data with write_slp(..., empty=True))")
    calib_err = []
    for s, tab in calib.items():
        r0 = next(r for r in rows if r["subject"] == s)
        tt = table_from_extrinsics(r0["depth_R"], r0["depth_t"])
        ang = np.degrees(np.arccos(np.clip(float(np.dot(tab.normal, tt.normal)), -1, 1)))
        # the plane's error where the patient lies: the offset along the normal at the table's centre
        centre_cam = -tt.R.T @ tt.t
        calib_err.append((ang, 1000 * abs(float(tab.height(centre_cam)))))
    save_calibration(calib[subjects[0]], out / "calibration_subject1.json")
    tables = [calib[r["subject"]] for r in rows]
    cover = np.array([r["cover"] for r in rows])
    t1 = time.perf_counter()
    pred = predict_all(params, rows, batch, progress)
    t_pred = time.perf_counter() - t1
    t1 = time.perf_counter()
    ref, before, after = refine_all(body, pred, rows, refine_config, tables, batch, progress)
    t_ref = time.perf_counter() - t1
    me_p, me_r = mesh_errors(pred, truth, body), mesh_errors(ref, truth, body)
    mesh = {"predict": summarise(me_p, cover), "refine": summarise(me_r, cover)}
    iso = {"predict": isocenter_errors(body, pred, truth, tables), "refine": isocenter_errors(body, ref, truth, tables)}
    table5 = {m: {p: {c: _stats(v["error"][cover == i]) for i, c in enumerate(COVERS)} | {"all": _stats(v["error"])}
                  for p, v in iso[m].items()} for m in iso}
    ce = np.array(calib_err)
    info = {"weights": str(weights), "patients": patients, "seed": seed if data is None else f"of {root}",
            "frames": len(rows), "predict_s": t_pred, "refine_s": t_ref, "wall_s": time.perf_counter() - t0,
            "calibration": {"angle_deg_max": float(ce[:, 0].max()), "offset_mm_max": float(ce[:, 1].max()),
                            "angle_deg_mean": float(ce[:, 0].mean()), "offset_mm_mean": float(ce[:, 1].mean())},
            "loss_before": {k: float(np.mean(v)) for k, v in before.items()},
            "loss_after": {k: float(np.mean(v)) for k, v in after.items()}, "data": "synthetic"}
    (out / "metrics.json").write_text(json.dumps({"info": info, "mesh": mesh, "table5": table5}, indent=2))
    with open(out / "frames.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["subject", "frame", "cover", *[f"{m}_{k}" for m in ("predict", "refine") for k in me_p],
                    *[f"{m}_{p}_mm" for m in ("predict", "refine") for p in PROTOCOLS]])
        for i, r in enumerate(rows):
            w.writerow([r["subject"], r["frame"], COVERS[r["cover"]],
                        *[f"{v[i]:.1f}" for me in (me_p, me_r) for v in me.values()],
                        *[f"{iso[m][p]['error'][i]:.1f}" for m in ("predict", "refine") for p in PROTOCOLS]])
    (out / "views").mkdir(exist_ok=True)
    for i in range(min(views, len(rows))):
        r = rows[i]
        tt = table_from_extrinsics(truth["R"][i], truth["t"][i])
        for p in PROTOCOLS:
            res = measure(body, ref.vertices[i], ref.joints3d[i], tables[i], p)
            tru = measure(body, truth["vertices"][i], truth["joints"][i], tt, p)
            img = side_view(body, ref.vertices[i], ref.joints3d[i], tables[i], res, truth=tru)
            cv2.imwrite(str(out / "views" / f"s{r['subject']:03d}_{COVERS[r['cover']]}_{p}.png"), img)
    return write_report(out, mesh, table5, info)


def write_report(out: Path, mesh: dict, table5: dict, info: dict) -> Path:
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
         "## Isocentering: centre-height error, mm (the paper's Table 5)", "",
         "| protocol | paper (CT, mean) | predict mean | median | max | predict + refine mean | median | max |",
         "|---|---|---|---|---|---|---|---|"]
    for p in PROTOCOLS:
        a, b = table5["predict"][p]["all"], table5["refine"][p]["all"]
        L.append(f"| {p} | {PAPER_TABLE5[p]} | {a['mean']:.1f} | {a['median']:.1f} | {a['max']:.1f} | "
                 f"**{b['mean']:.1f}** | {b['median']:.1f} | {b['max']:.1f} |")
    L += ["", f"Radiographers (paper's reference): {RADIOGRAPHERS_MEDIAN} mm median.", "",
          "Per cover (mean mm, predict -> predict + refine):", "",
          "| protocol | " + " | ".join(COVERS) + " |", "|---|---|---|---|"]
    for p in PROTOCOLS:
        L.append(f"| {p} | " + " | ".join(f"{table5['predict'][p][c_]['mean']:.1f} -> {table5['refine'][p][c_]['mean']:.1f}"
                                          for c_ in COVERS) + " |")
    L += ["", "## The mesh, mm (14 keypoints; camera frame)", "",
          "| cover | frames | method | abs MPJPE | root-aligned MPJPE | PA-MPJPE | PVE-T-SC | translation |",
          "|---|---|---|---|---|---|---|---|"]
    for c_ in ("all", *COVERS):
        for m in ("predict", "refine"):
            r = mesh[m].get(c_)
            if r:
                L.append(f"| {c_} | {r['frames']} | {m} | {r['abs_mpjpe']:.1f} | {r['mpjpe']:.1f} | {r['pa_mpjpe']:.1f} | "
                         f"{r['pve_t_sc']:.1f} | {r['transl_err']:.1f} |")
    lb, la = info["loss_before"], info["loss_after"]
    L += ["", "Refine's loss terms, mean before -> after: " + ", ".join(f"{k} {lb[k]:.3g} -> {la[k]:.3g}" for k in lb),
          "", "Definitions: `patient_jax/isocenter.py` (parts, thickness, centre = half the part's top height above "
          "the table) and `patient_jax/clinical.py`. Every frame: `frames.csv`; side views: `views/`.", ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(L))
    return path
