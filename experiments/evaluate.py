"""Evaluate the trained runs and write the paper's keypoint tables (Markdown and JSON).

    python experiments/evaluate.py --runs out/runs --data out/slp --out out/eval

`--runs` holds the runs of the training scripts: `rgb/` and `depth/` (train_keypoints.py),
`fusion/` (train_fusion.py) and, optionally, `regressor/` (train_regressor.py). `--data` is an SLP-layout root: real SLP, or `patient-jax
synth-slp` output (then every figure is on synthetic data, and the tables say so). Each
lab present is evaluated on its test split: danaLab's subjects 91-102, and simLab (the
shifted domain, test only).

Written to --out:
- `table1_2a.md/json`: 2D MPJPE in depth-frame px and in cm (each joint's pixel error at
  the depth under the true joint, `err * z / f`), overall and per cover, for RGB, D and
  RGBD (the learned fusion score), beside two fusion baselines: the mean (s = 0.5) and the
  oracle (s = 1 where the RGB branch's error is lower), the upper bound of the rule;
- `table4.md/json`: PCK@0.3 (torso: R_Shoulder to L_Hip) per joint for the 12 limb joints
  and their mean, for RGB, D and RGBD;
- `table2b.md/json` (with a `regressor/` run, train_regressor.py, on data with `synth.npz`
  labels): 3D MPJPE, PA-MPJPE and PVE-T-SC of the regressor's mesh fed heatmaps drawn from
  the true keypoints (its upper bound) and from RGB, D and RGBD keypoints, per cover;
- pictures per lab: `overlays_<lab>.png` (per cover: true keypoints green, predicted red,
  on the depth and RGB crops, for RGBD and each branch), `score_hist_<lab>.png` (the
  learned fusion score per cover), `worst8_<lab>.png` (the crops of largest RGBD error).
All 14 labelled joints count (SLP labels occluded joints too).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from patient_jax.datasets import COVERS  # noqa: E402
from patient_jax.evaluation import (JOINT_NAMES, batched_apply, crop_heatmaps, decode_keypoints, fuse,  # noqa: E402
                                    keypoint_table, load_fusion_run, load_keypoint_run, oracle_scores,
                                    pixels_to_cm, read_run)
from patient_jax.input_pipeline import CropCache, eval_inputs  # noqa: E402
from patient_jax.metrics import pck  # noqa: E402
from patient_jax.xla import jit  # noqa: E402

METHODS = ("RGB", "D", "RGBD", "RGBD mean (s = 0.5)", "RGBD oracle")
PAPER_T1 = {"RGB": 17.1, "D": 14.2, "RGBD": 13.2}  # 2D MPJPE px on SLP (REFERENCE.md)


def evaluate_keypoints(runs: Path, data: Path, out: Path, batch: int = 32, labs=("danaLab", "simLab")) -> dict:
    m_rgb, v_rgb, c_rgb = load_keypoint_run(runs / "rgb", "rgb")
    m_dep, v_dep, c_dep = load_keypoint_run(runs / "depth", "depth")
    fus, v_fus, _ = load_fusion_run(runs / "fusion")
    size = c_dep["input_size"]
    apply_r = jit(lambda b: (lambda o: {"hm": o[0], "f": o[1]["features"]})(m_rgb.apply(v_rgb, b["image"])))
    apply_d = jit(lambda b: (lambda o: {"hm": o[0], "f": o[1]["features"]})(m_dep.apply(v_dep, b["image"])))
    apply_f = jit(lambda b: fus.apply(v_fus, b["fr"], b["fd"], b["hr"], b["hd"])[1]["score"])
    results, keep = {}, {}
    for lab in labs:
        if not (data / lab).is_dir():
            continue
        cache = CropCache(data, split="test", lab=lab, size=size, cache_dir=out / "data_cache")
        a = cache.arrays
        r = batched_apply(apply_r, {"image": eval_inputs(cache, "rgb")}, batch)
        d = batched_apply(apply_d, {"image": eval_inputs(cache, "depth")}, batch)
        s_learned = batched_apply(apply_f, {"fr": r["f"], "fd": d["f"], "hr": r["hm"], "hd": d["hm"]}, batch)
        gt = a["joints_frame"]
        xy = {"RGB": decode_keypoints(r["hm"], a["box"]), "D": decode_keypoints(d["hm"], a["box"])}
        err = {m: np.linalg.norm(xy[m] - gt, axis=-1) for m in xy}
        scores = {"RGBD": s_learned, "RGBD mean (s = 0.5)": np.full(len(gt), 0.5, np.float32),
                  "RGBD oracle": oracle_scores(err["RGB"], err["D"])}
        for m, s in scores.items():
            xy[m] = decode_keypoints(fuse(r["hm"], d["hm"], s), a["box"])
            err[m] = np.linalg.norm(xy[m] - gt, axis=-1)
        hits = {m: np.asarray(pck(xy[m], gt, threshold=0.3)) for m in METHODS}
        cm = {m: pixels_to_cm(err[m], a["joint_z"], a["focal"][:, None]) for m in METHODS}
        keep[lab] = {"xy": xy, "arrays": a, "score": np.asarray(s_learned), "err": err}
        results[lab] = {"examples": int(len(gt)), "px": keypoint_table({m: err[m] for m in METHODS}, hits, a["cover"]),
                        "cm": keypoint_table(cm, hits, a["cover"]),
                        "rgb_better_fraction": float(scores["RGBD oracle"].mean()),
                        "mean_learned_score": float(np.mean(s_learned))}
    if not results:
        raise FileNotFoundError(f"no danaLab/ or simLab/ test data under {data}")
    return results, keep


def _script(name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"exp_{name}", Path(__file__).resolve().parent / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


MESH_INPUTS = ("true keypoints", "RGB", "D", "RGBD")


def evaluate_meshes(runs: Path, data: Path, keep: dict, batch: int = 32) -> dict:
    """Table 2B: the regressor fed heatmaps drawn from each method's keypoints (and from the
    true ones, its upper bound) on each lab's test crops; 3D MPJPE (hips' midpoint aligned)
    and PA-MPJPE over the 14 keypoints and PVE-T-SC, mm, against `synth.npz`'s bodies (in
    the depth camera's frame). Labs without synth.npz (real SLP) are skipped: no 3D labels."""
    import smpl
    from patient_jax.metrics import mpjpe_3d, pa_mpjpe, pve_t_sc
    raw, variables = read_run(runs / "regressor", "regressor", "train_regressor.py")
    tr = _script("train_regressor")
    rc = tr.RegressorConfig(**{k: v for k, v in raw.items() if k in tr.RegressorConfig.__dataclass_fields__})
    body, net, pcfg = smpl.load(rc.body_model), tr.build_model(rc), tr.pair_config(rc, clean=True)

    @jit
    def predict(b):
        out, _ = net.apply(variables, b["heatmaps"])
        return {"keypoints3d": smpl.keypoints(body, smpl.forward(body, out["betas"], out["rotmat"])),
                "betas": out["betas"]}

    results = {}
    for lab, k in keep.items():
        a = k["arrays"]
        gts = []
        for subj, frame in zip(a["subject"], a["frame"]):
            path = data / lab / f"{int(subj):05d}" / "synth.npz"
            if not path.is_file():
                break
            with np.load(path, allow_pickle=False) as z:
                kp = z["keypoints3d"][int(frame) - 1] @ z["depth_R"].T + z["depth_t"]  # table -> depth camera
                gts.append((kp, z["betas"][:body.num_betas]))
        if len(gts) != len(a["subject"]):
            continue
        kp_gt = np.stack([g[0] for g in gts]).astype(np.float32)
        betas_gt = np.stack([g[1] for g in gts]).astype(np.float32)
        inputs = {"true keypoints": a["joints_frame"], **{m: k["xy"][m] for m in ("RGB", "D", "RGBD")}}
        res = {}
        for m, xy in inputs.items():
            hm, _ = crop_heatmaps(xy, pcfg)
            p = batched_apply(predict, {"heatmaps": hm}, batch)
            per = {"mpjpe_mm": 1000 * np.asarray(mpjpe_3d(p["keypoints3d"], kp_gt)),
                   "pa_mpjpe_mm": 1000 * np.asarray(pa_mpjpe(p["keypoints3d"], kp_gt)),
                   "pve_t_sc_mm": 1000 * np.asarray(pve_t_sc(body, p["betas"], betas_gt))}
            row = {}
            for name, v in per.items():
                row[name] = {"all": float(np.mean(v))}
                for i, c in enumerate(COVERS):
                    if np.any(a["cover"] == i):
                        row[name][c] = float(np.mean(v[a["cover"] == i]))
            res[m] = row
        results[lab] = res
    return results


def _data_tag(data: Path) -> str:
    """What the figures are on: synthetic (a synth.json beside the labs) or the SLP folder."""
    return "synthetic SLP, rendered by patient-jax synth-slp" if (data / "synth.json").is_file() else f"SLP at {data}"


def write_tables(results: dict, out: Path, data: Path, runs: Path) -> None:
    tag = _data_tag(data)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1_2a.json").write_text(json.dumps({"data": tag, "runs": str(runs), "results": results}, indent=2))
    lines = [f"# Table 1 / 2A: 2D MPJPE on {tag}", "",
             "Per example, all 14 joints; px in the depth frame, cm at the depth under each true joint. "
             "The paper's figures (real SLP, 256 x 256 input) are "
             + ", ".join(f"{m} {v}" for m, v in PAPER_T1.items()) + " px.", ""]
    for lab, res in results.items():
        covers = [c for c in COVERS if c in res["px"]["RGB"]["mpjpe"]]
        lines += [f"## {lab} test ({res['examples']} crops; RGB better on {res['rgb_better_fraction']:.2f}, "
                  f"mean learned score {res['mean_learned_score']:.2f})", "",
                  "| method | all px | " + " | ".join(f"{c} px" for c in covers) + " | all cm | "
                  + " | ".join(f"{c} cm" for c in covers) + " |",
                  "|---" * (3 + 2 * len(covers)) + "|"]
        for m in METHODS:
            px, cm = res["px"][m]["mpjpe"], res["cm"][m]["mpjpe"]
            lines.append(f"| {m} | {px['all']:.2f} | " + " | ".join(f"{px[c]:.2f}" for c in covers)
                         + f" | {cm['all']:.2f} | " + " | ".join(f"{cm[c]:.2f}" for c in covers) + " |")
        lines.append("")
    (out / "table1_2a.md").write_text("\n".join(lines))
    limbs = JOINT_NAMES[:12]
    t4 = {lab: {m: {**{j: 100 * res["px"][m]["pck_joint"][j] for j in limbs},
                    "mean": 100 * float(np.mean([res["px"][m]["pck_joint"][j] for j in limbs]))}
                for m in ("RGB", "D", "RGBD")} for lab, res in results.items()}
    (out / "table4.json").write_text(json.dumps({"data": tag, "pck03_percent": t4}, indent=2))
    lines = [f"# Table 4: PCK@0.3 (torso) per joint, % ({tag})", "",
             "The paper's RGBD mean on SLP is 97.9.", ""]
    for lab, rows in t4.items():
        lines += [f"## {lab} test", "", "| method | " + " | ".join(limbs) + " | mean |", "|---" * (len(limbs) + 2) + "|"]
        for m, row in rows.items():
            lines.append(f"| {m} | " + " | ".join(f"{row[j]:.1f}" for j in limbs) + f" | {row['mean']:.1f} |")
        lines.append("")
    (out / "table4.md").write_text("\n".join(lines))


def write_table2b(mesh: dict, out: Path, data: Path) -> None:
    tag = _data_tag(data)
    (out / "table2b.json").write_text(json.dumps({"data": tag, "results": mesh}, indent=2))
    lines = [f"# Table 2B: the mesh from the regressor fed each input, mm ({tag})", "",
             "3D MPJPE (hips' midpoint aligned) and PA-MPJPE over the 14 keypoints, PVE-T-SC of the "
             "shape. The regressor sees heatmaps drawn from the keypoints in the pairs' crop. "
             "The paper's SLP figures: PA-MPJPE RGB 83.4 / D 78.3 / RGBD 77.3, "
             "PVE-T-SC 17.3 / 14.5 / 13.3.", ""]
    for lab, res in mesh.items():
        covers = [c for c in COVERS if c in res["RGB"]["mpjpe_mm"]]
        cols = [(n, c) for n in ("mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm") for c in ["all", *covers]]
        lines += [f"## {lab} test", "", "| input | " + " | ".join(f"{n[:-3]} {c}" for n, c in cols) + " |",
                  "|---" * (len(cols) + 1) + "|"]
        for m, row in res.items():
            lines.append(f"| {m} | " + " | ".join(f"{row[n][c]:.1f}" for n, c in cols) + " |")
        lines.append("")
    (out / "table2b.md").write_text("\n".join(lines))


def _to_crop(xy, box, size):
    """Depth-frame px -> crop px (the crops' convention: p = (x - x0) * S / side - 0.5)."""
    return (xy - box[:, None, :2]) * (size / box[:, None, 2:3]) - 0.5


def write_pictures(keep: dict, out: Path, scale: int = 3) -> list[Path]:
    """Per lab: `overlays_<lab>.png` (per cover, the first crop: true keypoints green, RGBD
    red, on depth and RGB, then each branch's own), `score_hist_<lab>.png` (the learned
    fusion score per cover) and `worst8_<lab>.png` (the 8 crops of largest RGBD error)."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from patient_jax.viz import depth_image, draw_keypoints, label

    written = []
    for lab, k in keep.items():
        a = k["arrays"]
        S = a["rgb"].shape[1]
        crop = {m: _to_crop(k["xy"][m], a["box"], S) * scale + (scale - 1) / 2 for m in ("RGB", "D", "RGBD")}
        gt = _to_crop(a["joints_frame"], a["box"], S) * scale + (scale - 1) / 2

        def tiles(i, methods=("RGBD",), prefix=""):
            dep = cv2.resize(depth_image(a["depth"][i, ..., 0]), (S * scale, S * scale), interpolation=cv2.INTER_NEAREST)
            rgb = cv2.resize(np.ascontiguousarray(a["rgb"][i][..., ::-1]), (S * scale, S * scale))
            out_t = []
            for m in methods:
                for base, name in ((dep, "depth"), (rgb, "RGB")):
                    t = draw_keypoints(draw_keypoints(base, gt[i], (0, 200, 0)), crop[m][i], (0, 0, 255))
                    text = f"{prefix}{m} {float(np.mean(k['err'][m][i])):.0f}px" if name == "depth" else "(rgb)"
                    out_t.append(label(t, text))
            return out_t

        rows = []
        for ci, c in enumerate(COVERS):
            idx = np.flatnonzero(a["cover"] == ci)
            if len(idx):
                rows.append(np.concatenate(tiles(int(idx[0]), ("RGBD", "RGB", "D"), f"{c} "), 1))
        if rows:
            p = out / f"overlays_{lab}.png"
            cv2.imwrite(str(p), np.concatenate(rows, 0))
            written.append(p)
        worst = np.argsort(-np.mean(k["err"]["RGBD"], -1))[:8]
        grid = [np.concatenate(tiles(int(i)), 0) for i in worst]  # depth over RGB
        p = out / f"worst8_{lab}.png"
        cv2.imwrite(str(p), np.concatenate(grid, 1))
        written.append(p)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for ci, c in enumerate(COVERS):
            sel = a["cover"] == ci
            if sel.any():
                ax.hist(k["score"][sel], bins=np.linspace(0, 1, 21), alpha=0.5, label=f"{c} ({sel.sum()})")
        ax.set_xlabel("fusion score s = P(RGB more reliable)")
        ax.set_ylabel("crops")
        ax.set_title(f"{lab} test: the learned score per cover")
        ax.legend()
        fig.tight_layout()
        p = out / f"score_hist_{lab}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="out/runs", help="folder of the training runs (rgb/, depth/, fusion/)")
    p.add_argument("--data", default="out/slp", help="SLP-layout root (danaLab/ and/or simLab/)")
    p.add_argument("--out", default="out/eval")
    p.add_argument("--batch", type=int, default=32)
    a = p.parse_args(argv)
    runs, data, out = Path(a.runs), Path(a.data), Path(a.out)
    try:
        res, keep = evaluate_keypoints(runs, data, out, a.batch)
        mesh = {}
        if (runs / "regressor" / "config.json").is_file():
            mesh = evaluate_meshes(runs, data, keep, a.batch)
        else:
            print(f"evaluate: no regressor run at {runs / 'regressor'}: Table 2B skipped", file=sys.stderr)
    except (FileNotFoundError, ValueError) as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    write_tables(res, out, data, runs)
    pics = write_pictures(keep, out)
    if mesh:
        write_table2b(mesh, out, data)
        for lab, r in mesh.items():
            print(f"{lab}: PA-MPJPE mm " + ", ".join(f"{m} {r[m]['pa_mpjpe_mm']['all']:.1f}" for m in r))
    for lab, r in res.items():
        print(f"{lab}: 2D MPJPE px " + ", ".join(f"{m} {r['px'][m]['mpjpe']['all']:.2f}" for m in METHODS))
    print(f"-> {out}/table1_2a.md, table4.md" + (", table2b.md" if mesh else "") + " (and .json), "
          + ", ".join(p.name for p in pics))
    return 0


if __name__ == "__main__":
    sys.exit(main())
