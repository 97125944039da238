"""`patient-jax demo`, `body`, `synth-pairs`, `synth-slp` and `info`: the body model and the
synthetic data, as pictures, meshes and SLP-layout folders.

Letters: N bodies, V vertices, J joints, S betas.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

import data_synth as ds
import smpl
from data_synth.poses import lying_pose
from data_synth.scene import SceneConfig
from data_synth.slp import depth_to_png, write_slp
from data_synth.slp_layout import COVERS, parse_subjects, subject_dir
from patient_jax.viz import heatmap_overlay, label, render_mesh, render_mesh_camera, tile

__all__ = ["load_model", "body_pictures", "pair_grid", "synth_slp", "contact_sheet", "run_demo", "model_info"]


def load_model(spec: str):
    """`(model, description)`: "open" (shipped), an SMPL .pkl/.npz path, or "random" (an
    SMPL-sized model that is not a body; for speed and API checks)."""
    if spec == "random":
        from smpl.testing import random_model  # test helper: loaded only when asked for
        return random_model(), "random SMPL-sized model (not a body; for speed and API checks)"
    return smpl.load(spec), spec


def model_info(spec: str) -> str:
    """A body model's one-line summary and its joints (`patient-jax info`)."""
    model, src = load_model(spec)
    joints = ", ".join(f"{i}:{n}(parent {p})" for i, (n, p) in enumerate(zip(model.joint_names, model.parents)))
    return f"{src}: {model}\njoints: {joints}"


def _body_cases(S: int, J: int) -> list:
    """(name, betas, pose, views): the mean body, +-2 sigma of the first three shape
    components, the T-pose and a lying pose."""
    zero = np.zeros((J, 3))
    cases = [("mean", np.zeros(S), zero, ("front", "side"))]
    for k in range(min(3, S)):
        for sgn in (-2, 2):
            b = np.zeros(S)
            b[k] = sgn
            cases.append((f"beta{k}{'+' if sgn > 0 else '-'}2", b, zero, ("front", "side")))
    cases.append(("tpose", np.zeros(S), zero, ("front", "top")))
    cases.append(("lying", np.zeros(S), lying_pose(), ("top", "side")))
    return cases


def body_pictures(spec: str, out, size: int = 512) -> dict:
    """Renders (front, side) and meshes of the mean body, +-2 sigma of the first three shape
    components, the T-pose and a lying pose, a contact sheet (`bodies.png`) and
    `bodies.json`, into `out`."""
    model, src = load_model(spec)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cases = _body_cases(model.num_betas, model.num_joints)
    results, files = {}, []
    outs = [smpl.forward(model, b, p) for _, b, p, _ in cases]
    allv = np.concatenate([np.asarray(o.vertices) for o in outs])
    centre = (allv.max(0) + allv.min(0)) / 2
    half = 0.55 * float(np.max(allv.max(0) - allv.min(0)))
    tiles = []
    for (name, b, p, views), o in tqdm(list(zip(cases, outs)), desc="rendering bodies"):
        v = np.asarray(o.vertices)
        files.append(str(smpl.save_mesh(out / f"{name}.ply", v, model)))
        row = []
        for view in views:
            img = render_mesh(v, model.faces, view, size, bounds=(centre, half))
            path = out / f"{name}_{view}.png"
            cv2.imwrite(str(path), img)
            files.append(str(path))
            row.append(label(img, f"{name} ({view})"))
        tiles.append(np.concatenate(row, 1))
        results[name] = {"height_m": float(np.ptp(v[:, 1])) if name != "lying" else float(np.ptp(v[:, 2])),
                         "betas": np.asarray(b).tolist()}
    sheet = out / "bodies.png"
    cv2.imwrite(str(sheet), tile(tiles, 2))
    files.append(str(sheet))
    (out / "bodies.json").write_text(json.dumps({"model": src, "bodies": results, "files": files}, indent=2))
    print(f"wrote {len(files)} files (renders, meshes, bodies.png contact sheet, bodies.json) to {out}")
    return results


def pair_grid(spec: str, out, n: int = 16, size: int = 192, seed: int = 0) -> Path:
    """A PNG grid of `n` synthetic training pairs (`pairs.png`): input heatmaps with the clean
    2D skeleton, and the posed mesh seen from the pair's (crop) camera; `pairs.npz` and
    `pairs.json` beside it."""
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    model, src = load_model(spec)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = ds.PairConfig()
    b = jax.tree_util.tree_map(np.asarray, ds.sample_pairs(jax.random.PRNGKey(seed), model, cfg, n))
    verts = np.asarray(smpl.forward(model, b["betas"], b["pose"], b["transl"]).vertices)
    names = ["supine", "left lateral", "right lateral", "prone"]
    tiles = []
    for i in tqdm(range(n), desc="drawing pairs"):
        left = heatmap_overlay(b["heatmaps"][i], b["keypoints2d"][i], b["visible"][i], size)
        vc = verts[i] @ b["cam_R"][i].T + b["cam_t"][i]
        right = render_mesh_camera(vc, model.faces, b["cam_K"][i], size, scale=size / cfg.heatmap_size)
        lying = names[b["lying"][i]] if b["lying"][i] >= 0 else "bank"
        tiles.append(np.concatenate([label(left, f"#{i} {lying}"), right], 1))
    path = out / "pairs.png"
    cv2.imwrite(str(path), tile(tiles, 4))
    np.savez_compressed(out / "pairs.npz", **b)
    (out / "pairs.json").write_text(json.dumps({"model": src, "n": n, "seed": seed,
                                                "visible_fraction": float(b["visible"].mean()),
                                                "files": [str(path), str(out / "pairs.npz")]}, indent=2))
    print(f"wrote {path} ({n} pairs), pairs.npz and pairs.json to {out}")
    return path


def synth_slp(spec: str, out, subjects="2", frames: int = 3, lab: str = "danaLab", seed: int = 0,
              sheet_subjects: int = 4, scenes: str = "lab", batch: int = 3, empty: bool = False) -> dict:
    """Synthetic RGB-D patient scenes in the SLP layout (`data_synth.slp.write_slp`), plus a
    contact sheet (`contact_sheet.png`). `subjects`: a count or ids/ranges (`parse_subjects`).
    `scenes`: "lab" renders the lab's fixed scenes (`data_synth.scene.LAB_CONFIGS`), "random"
    the randomised training domain (`SceneConfig()`) into the lab's folder. `batch`: frames
    rendered at once (the sensor noise's keys are split per batch, so the same seed and batch
    give the same files); `empty`: an empty-table frame per subject (the calibration's)."""
    if scenes not in ("lab", "random"):
        raise ValueError(f"--scenes must be 'lab' or 'random', got {scenes!r}")
    ids = parse_subjects(str(subjects)) if isinstance(subjects, str) else [int(s) for s in subjects]
    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    model, src = load_model(spec)
    out = Path(out)
    summary = write_slp(out, model, ids, frames, seed=seed, lab=lab,
                        cfg=SceneConfig() if scenes == "random" else None, scenes=scenes, batch=batch, empty=empty)
    cv2.imwrite(str(out / "contact_sheet.png"), contact_sheet(out, lab, summary["subjects"][:sheet_subjects], frame=1))
    print(f"wrote {len(ids)} subjects ({ids[0]}..{ids[-1]}) x {frames} frames x {len(COVERS)} covers "
          f"({src}) to {out / lab}, and {out / 'contact_sheet.png'}")
    return summary


def contact_sheet(root, lab: str, subjects, frame: int = 1, height: int = 384) -> np.ndarray:
    """One row per subject: RGB and depth for each cover (BGR uint8)."""
    rows = []
    for s in subjects:
        sdir = subject_dir(root, lab, s)
        tiles = []
        for c in COVERS:
            rgb = cv2.imread(str(sdir / "RGB" / c / f"image_{frame:06d}.png"))
            if rgb is None:
                raise FileNotFoundError(f"missing RGB image for subject {s}, {c}, frame {frame} under {sdir}")
            dep = depth_to_png(np.load(sdir / "depthRaw" / c / f"{frame:06d}.npy", allow_pickle=False))
            for n, im in enumerate((rgb, dep)):
                im = cv2.resize(im, (int(round(im.shape[1] * height / im.shape[0])), height),
                                interpolation=cv2.INTER_AREA)
                tiles.append(label(im, f"{s:05d} {c}") if n == 0 else im)
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate(rows, 0)


def run_demo(spec: str = "open", out="out/demo", n: int = 256, meshes: int = 4, pairs: int = 16, scenes: int = 2,
             seed: int = 0) -> dict:
    """`patient-jax demo`: pose `n` random bodies through the jitted forward pass (timed),
    write `meshes` of them and `summary.json`, then the body pictures (`body/`), `pairs`
    training pairs (`pairs/`) and `scenes` subjects of SLP-layout scenes (`slp/`)."""
    model, src = load_model(spec)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"model: {src}: {model}")
    kb, kp = jax.random.split(jax.random.PRNGKey(seed))
    betas = jax.random.normal(kb, (n, model.num_betas))
    pose = 0.25 * jax.random.normal(kp, (n, model.num_joints, 3))
    fwd = jax.jit(smpl.forward)
    t0 = time.perf_counter()
    res = jax.block_until_ready(fwd(model, betas, pose))
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jax.block_until_ready(fwd(model, betas, pose))
    t_run = time.perf_counter() - t0
    files = [str(smpl.save_mesh(out / f"body_{i:03d}.ply", res.vertices[i], model))
             for i in tqdm(range(min(n, meshes)), desc="writing meshes")]
    if spec != "random":
        body_pictures(spec, out / "body", 384)
    if pairs > 0:  # synthetic training pairs for the mesh regressor
        pair_grid(spec, out / "pairs", pairs, 192, seed)
    if scenes > 0:  # synthetic RGB-D scenes in the SLP layout
        synth_slp(spec, out / "slp", str(scenes), 2, "danaLab", seed, 4)
    summary = {"model": src, "num_bodies": n, "compile_s": t_compile, "forward_samples_per_s": n / t_run,
               "meshes": files,
               "joints": {name: np.asarray(res.joints[0, j]).round(5).tolist() for j, name in
                          enumerate(model.joint_names)}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"posed {n} bodies ({n / t_run:,.0f} samples/s after a {t_compile:.1f} s compile); "
          f"wrote {len(files)} meshes and summary.json to {out}")
    return summary
