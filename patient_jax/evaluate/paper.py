"""The paper's tables from the trained runs (Markdown and JSON), `experiments/evaluate.py`.

    python experiments/evaluate.py --runs out/runs --data out/slp --out out/eval
    run_evaluation(runs, data, out)                       # the same, from Python
    python experiments/evaluate.py --merge-table3 A/table3.json B/table3.json --out out/t3

`--runs` holds the runs of the training scripts: `rgb/` and `depth/` (train_keypoints.py),
`fusion/` (train_fusion.py) and, optionally, `regressor/` (train_regressor.py) and the
ablations reproduce.py makes. `--data` is an SLP-layout root: real SLP, or `patient-jax
synth-slp` output (then every figure is on synthetic data, and the tables say so). Each
lab present is evaluated on its test split: danaLab's subjects 91-102, and simLab (the
shifted domain, test only).

Written to --out:
- `table1_2a.md/json`: 2D MPJPE in depth-frame px and in cm (each joint's pixel error at
  the depth under the true joint, `err * z / f`), overall and per cover, for RGB, D and
  RGBD (the learned fusion score), beside two fusion baselines: the mean (s = 0.5) and the
  oracle (s = 1 where the RGB branch's error is lower), the upper bound of the rule; and,
  beyond the paper, the per-joint oracle (each joint from its better branch: the bound of a
  score per joint; `rgb_better_joints` is how often RGB is that branch);
- `table4.md/json`: PCK@0.3 (torso: R_Shoulder to L_Hip) per joint for the 12 limb joints
  and their mean, for RGB, D and RGBD;
- `table2b.md/json` (with a `regressor/` run, train_regressor.py, on data with `synth.npz`
  labels): 3D MPJPE, PA-MPJPE and PVE-T-SC of the regressor's mesh fed heatmaps drawn from
  the true keypoints (its upper bound) and from RGB, D and RGBD keypoints, per cover; a
  method's Gaussians have the amplitudes `predict` would draw from its heatmaps' confidence
  (`models.peak_mass`) for that regressor (`conf_ref`; 1 for one trained on clean heatmaps);
- `regressor.md/json` (with `regressor/`, and `regressor_noaug/` when present): the
  regressor alone on its held-out pairs (clean and augmented heatmaps) and on each lab's
  test crops from the true and the RGBD keypoints;
- `table3.md/json` (with `table3/scarce_<n>/` runs, as reproduce.py makes them): the depth
  detector fine-tuned on the same scarce labels from SimSiam on n unlabeled frames, per
  label draw (the run's `seed`), and a start's mean over several draws paired with scratch's
  (`table3_seeds`); `--merge-table3` joins the table3.json files of several evaluations
  (reproduce.py's parts) into one, evaluating nothing again (`merge_table3`);
- pictures per lab: `meshes_<lab>.png` (with a regressor: the true mesh and the one from
  the RGBD keypoints over the depth crop, per cover), `overlays_<lab>.png` (per cover:
  true keypoints green, predicted red, on the depth and RGB crops, for RGBD and each branch), `score_hist_<lab>.png` (the
  learned fusion score per cover), `worst8_<lab>.png` (the crops of largest RGBD error).
All 14 labelled joints count (SLP labels occluded joints too).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import matplotlib
import numpy as np

import smpl
from data_synth.pairs import confidence_amplitude
from data_synth.slp_layout import COVERS, KEYPOINT_NAMES
from patient_jax.data.pipeline import CropCache, eval_inputs, held_out_pairs
from patient_jax.data.readers import SLPDataset
from patient_jax.evaluate.keypoints import fuse, joint_oracle, keypoint_table, oracle_scores, pixels_to_cm
from patient_jax.evaluate.meshes import crop_heatmaps, mesh_errors, test_truth
from patient_jax.evaluate.report import save_table
from patient_jax.geometry.camera import crop_K, to_crop
from patient_jax.infer.batching import batched_apply
from patient_jax.infer.runs import load_fusion_run, load_keypoint_run, load_regressor, regressor_conf_ref
from patient_jax.metrics import LIMB_JOINTS, pck, per_cover
from patient_jax.models.decoding import decode_keypoints, peak_mass
from patient_jax.viz import depth_image, draw_keypoints, label, render_mesh_camera
from patient_jax.xla import jit

__all__ = ["main", "run_evaluation", "evaluate_keypoints", "evaluate_meshes", "evaluate_regressor_alone",
           "evaluate_table3", "table3_seeds", "regressor_errors", "score_by_cover", "PARTS", "weak_K", "METHODS",
           "PAPER_T1"]

METHODS = ("RGB", "D", "RGBD", "RGBD mean (s = 0.5)", "RGBD oracle", "RGBD per-joint oracle")
PAPER_T1 = {"RGB": 17.1, "D": 14.2, "RGBD": 13.2}  # 2D MPJPE px on SLP (REFERENCE.md)


def evaluate_keypoints(runs: Path, data: Path, out: Path, batch: int = 32, labs=("danaLab", "simLab"),
                       visible_only: bool = False) -> dict:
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
        d = batched_apply(apply_d, {"image": eval_inputs(cache, "depth", c_dep.get("depth_input", "median"))}, batch)
        s_learned = batched_apply(apply_f, {"fr": r["f"], "fd": d["f"], "hr": r["hm"], "hd": d["hm"]}, batch)
        gt = a["joints_frame"]
        xy = {"RGB": decode_keypoints(r["hm"], a["box"]), "D": decode_keypoints(d["hm"], a["box"])}
        conf = {"RGB": _peak_mass(r["hm"], batch), "D": _peak_mass(d["hm"], batch)}  # predict's confidence
        err = {m: np.linalg.norm(xy[m] - gt, axis=-1) for m in xy}
        scores = {"RGBD": s_learned, "RGBD mean (s = 0.5)": np.full(len(gt), 0.5, np.float32),
                  "RGBD oracle": oracle_scores(err["RGB"], err["D"])}
        for m, s in scores.items():
            fused = fuse(r["hm"], d["hm"], s)
            xy[m], conf[m] = decode_keypoints(fused, a["box"]), _peak_mass(fused, batch)
            err[m] = np.linalg.norm(xy[m] - gt, axis=-1)
        # beyond the paper: a branch per joint, the bound of a per-joint score
        xy["RGBD per-joint oracle"] = joint_oracle(xy["RGB"], xy["D"], err["RGB"], err["D"])
        err["RGBD per-joint oracle"] = np.linalg.norm(xy["RGBD per-joint oracle"] - gt, axis=-1)
        hits = {m: np.asarray(pck(xy[m], gt, threshold=0.3)) for m in METHODS}
        cm = {m: pixels_to_cm(err[m], a["joint_z"], a["focal"][:, None]) for m in METHODS}
        tab = {m: err[m] for m in METHODS}
        if visible_only:  # the tables over the joints the label flags visible (NaN elsewhere)
            hide = lambda d: {m: np.where(a["visible"] > 0, v, np.nan) for m, v in d.items()}  # noqa: E731
            tab, hits, cm = hide(tab), hide(hits), hide(cm)
        keep[lab] = {"xy": xy, "confidence": conf, "arrays": a, "score": np.asarray(s_learned), "err": err}
        results[lab] = {"examples": int(len(gt)), "joints": "visible only" if visible_only else "all 14",
                        "px": keypoint_table(tab, hits, a["cover"]),
                        "cm": keypoint_table(cm, hits, a["cover"]),
                        "rgb_better_fraction": float(scores["RGBD oracle"].mean()),
                        "rgb_better_joints": float(np.mean(err["RGB"] < err["D"])),
                        "mean_learned_score": float(np.mean(s_learned)),
                        "score_by_cover": score_by_cover(np.asarray(s_learned), err["RGB"], err["D"], a["cover"])}
    if not results:
        raise FileNotFoundError(f"no danaLab/ or simLab/ test data under {data}")
    return results, keep


def _peak_mass(heatmaps: np.ndarray, batch: int) -> np.ndarray:
    """`models.peak_mass` over `heatmaps [N, h, h, K]` in chunks: `[N, K]`."""
    return np.concatenate([np.asarray(peak_mass(heatmaps[i:i + batch])) for i in range(0, len(heatmaps), batch)])


def score_by_cover(score: np.ndarray, err_rgb: np.ndarray, err_depth: np.ndarray, cover: np.ndarray) -> dict:
    """Where the learned score picks the better branch: per cover (and "all"), the crops, the
    share on which RGB is the better branch (the oracle's label: its mean error over the
    joints is lower), the mean score, and the share on which the score's side of 0.5 agrees
    with that label. `score [N]`, `err_* [N, K]`, `cover [N]` (indices into COVERS)."""
    better = oracle_scores(err_rgb, err_depth) > 0.5
    picks = (np.asarray(score) > 0.5) == better
    groups = per_cover({"rgb_better": better.astype(np.float64), "mean_score": np.asarray(score, np.float64),
                        "picks_better": picks.astype(np.float64)}, cover)
    return {c: {"crops": g["frames"], **{k: g[k] for k in ("rgb_better", "mean_score", "picks_better")}}
            for c, g in groups.items()}


MESH_INPUTS = ("true keypoints", "RGB", "D", "RGBD")
MESH_METRICS = ("mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm")


def regressor_errors(predict, body, heatmaps: np.ndarray, kp_gt: np.ndarray, betas_gt: np.ndarray,
                     batch: int = 32) -> tuple[dict, dict]:
    """Per-example 3D MPJPE (hips' midpoint aligned), PA-MPJPE over the 14 keypoints and
    PVE-T-SC, mm (`evaluate.meshes.mesh_errors`), of the regressor fed `heatmaps`, and the
    PVE-T-SC of the mean shape (what no shape estimate scores); and the regressor's outputs."""
    p = batched_apply(predict, {"heatmaps": heatmaps}, batch)
    truth = {"keypoints3d": kp_gt, "betas": betas_gt}
    me = mesh_errors(p["keypoints3d"], p["betas"], truth, body)
    # the baseline of no shape estimate at all: the mean shape (betas = 0)
    mean = mesh_errors(p["keypoints3d"], np.zeros_like(betas_gt), truth, body)["pve_t_sc"]
    return {"mpjpe_mm": me["mpjpe"], "pa_mpjpe_mm": me["pa_mpjpe"], "pve_t_sc_mm": me["pve_t_sc"],
            "mean_shape_pve_t_sc_mm": mean}, p


def _per_cover(per: dict, cover: np.ndarray | None) -> dict:
    """`{name: [N]}` -> `{name: {"all": mean, cover: mean...}}` (`metrics.per_cover`, by name)."""
    groups = per_cover(per, np.zeros(len(next(iter(per.values()))), int) if cover is None else cover)
    groups = {"all": groups["all"]} if cover is None else groups
    return {name: {c: g[name] for c, g in groups.items()} for name in per}


def evaluate_meshes(runs: Path, data: Path, keep: dict, batch: int = 32, run: str = "regressor",
                    inputs=MESH_INPUTS) -> dict:
    """Table 2B: the regressor fed heatmaps drawn from each method's keypoints (and from the
    true ones, its upper bound) on each lab's test crops; 3D MPJPE (hips' midpoint aligned)
    and PA-MPJPE over the 14 keypoints and PVE-T-SC, mm, against `synth.npz`'s bodies (in
    the depth camera's frame). A method's Gaussians have the amplitudes `predict` gives them
    (`keep[lab]["confidence"][method]`, the fused heatmaps' `peak_mass`, through the run's
    `conf_ref`: 1 for a run trained without measured noise); the true keypoints' are 1.
    Labs without synth.npz (real SLP) are skipped: no 3D labels.
    Returns `{lab: {input: {metric: {cover: mm}}}}`; the RGBD outputs are kept in
    `keep[lab]["mesh"]` (for the pictures)."""
    rc, body, pcfg, predict = load_regressor(runs / run)
    conf_ref = regressor_conf_ref(rc)
    results = {}
    for lab, k in keep.items():
        a = k["arrays"]
        truth = test_truth(data, lab, a, body.num_betas)
        if truth is None:
            continue
        src = {"true keypoints": a["joints_frame"], **{m: k["xy"][m] for m in ("RGB", "D", "RGBD")}}
        res = {}
        for m in inputs:
            amp = None if m == "true keypoints" else np.asarray(confidence_amplitude(k["confidence"][m], conf_ref))
            hm, box = crop_heatmaps(src[m], pcfg, amplitude=amp)
            per, p = regressor_errors(predict, body, hm, truth["keypoints3d"], truth["betas"], batch)
            res[m] = _per_cover(per, a["cover"])
            if m == "RGBD":
                k.setdefault("mesh", {})[run] = {"pred": p, "box": box, "truth": truth, "per": per,
                                                 "heatmap_size": pcfg.heatmap_size}
        results[lab] = res
    return results


REGRESSOR_RUNS = {"regressor": "trained with the pairs' input augmentation",
                  "regressor_noaug": "trained on clean heatmaps (augment=false)"}


def evaluate_regressor_alone(runs: Path, data: Path, keep: dict, batch: int = 32) -> dict:
    """The regressor alone, for each of `regressor/` and `regressor_noaug/` present: on its
    held-out synthetic pairs (`eval_pairs` of `eval_seed`) with clean heatmaps (the upper
    bound) and with the training augmentation's heatmaps, and on each lab's test crops in
    `keep` (those with 3D labels) from the true and the RGBD keypoints. `{run: {input: {metric: mm}}}`."""
    out = {}
    for run in REGRESSOR_RUNS:
        if not (runs / run / "config.json").is_file():
            continue
        rc, body, pcfg, predict = load_regressor(runs / run)
        pairs = held_out_pairs(body, pcfg.heatmap_size, rc["eval_seed"], rc["eval_pairs"], rc["batch_size"])
        tgt_kp, tgt_b = np.asarray(pairs["keypoints3d"]), np.asarray(pairs["betas"])
        row = {}
        for name, hm in (("held-out pairs, clean heatmaps", pairs["clean_heatmaps"]),
                         ("held-out pairs, augmented heatmaps", np.asarray(pairs["heatmaps"]))):
            per, _ = regressor_errors(predict, body, hm, tgt_kp, tgt_b, batch)
            row[name] = _per_cover(per, None)
        for lab in keep:  # each lab's test crops with 3D labels (synth.npz)
            mesh = evaluate_meshes(runs, data, {lab: keep[lab]}, batch, run, ("true keypoints", "RGBD"))
            for m, r in mesh.get(lab, {}).items():
                row[f"{lab} test, {m}"] = r
        out[run] = row
    return out


def _ssl_run(init: str) -> dict:
    """What a fine-tune's `init` SimSiam run pretrained on: `{"unlabeled": n, "views": {flip_prob,
    crop_scale_min} or None, "probe": probe.json or None}` (n = 0: from scratch). n counts the
    depth crops (`source="crops"`: the training split of `data_root` and `unlabeled_root`, or its
    `num_frames` subset) or the whole frames (`source="frames"`) it read. A run recorded before
    `flip_prob` was a field mirrored its views with 0.5."""
    if not init:
        return {"unlabeled": 0, "views": None, "probe": None}
    cfg_path = Path(init) / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"Table 3: the SimSiam run {init} behind a fine-tune has no config.json")
    rc = json.loads(cfg_path.read_text())
    roots = [rc["data_root"]] + ([rc["unlabeled_root"]] if rc.get("unlabeled_root") else [])
    if rc.get("source", "frames") == "crops":
        n = sum(len(SLPDataset(r, split="train", covers=tuple(rc["covers"]), modalities=("depth",), lab=rc["lab"]))
                for r in roots)
    else:
        n = len(SLPDataset(rc["data_root"], split="train", modalities=("depth",)))  # load_depth_frames' frames
    probe = Path(init) / "probe.json"
    return {"unlabeled": min(n, int(rc["num_frames"])) if rc.get("num_frames") else n,
            "views": {"flip_prob": float(rc.get("flip_prob", 0.5)), "crop_scale_min": float(rc["crop_scale_min"])},
            "probe": json.loads(probe.read_text()) if probe.is_file() else None}


def evaluate_table3(runs: Path, data: Path, out: Path, batch: int = 32) -> dict:
    """Table 3: the depth detectors of `runs/table3/scarce_*/` (fine-tuned on scarce labels from
    SimSiam on n unlabeled crops, n = 0: from scratch) on the danaLab test split: 2D MPJPE px
    per cover and PCK@0.3, with the k-NN probe of each backbone on the validation crops (its
    run's `probe.json`). Rows grouped by label fraction. `{}` without such runs."""
    dirs = sorted((runs / "table3").glob("scarce_*")) if (runs / "table3").is_dir() else []
    rows = []
    for d in dirs:
        if not (d / "config.json").is_file():
            continue
        model, v, rc = load_keypoint_run(d, "depth")
        cache = CropCache(data, split="test", lab="danaLab", size=rc["input_size"], cache_dir=out / "data_cache")
        a = cache.arrays
        apply = jit(lambda b, model=model, v=v: {"hm": model.apply(v, b["image"])[0]})
        hm = batched_apply(apply, {"image": eval_inputs(cache, "depth", rc.get("depth_input", "median"))}, batch)["hm"]
        xy = decode_keypoints(hm, a["box"])
        err = np.linalg.norm(xy - a["joints_frame"], axis=-1)
        hits = np.asarray(pck(xy, a["joints_frame"], threshold=0.3))
        n_train = len(SLPDataset(rc["data_root"], split="train", covers=tuple(rc["covers"]), modalities=("depth",),
                                 lab=rc["lab"]))
        t = keypoint_table({"D": err}, {"D": hits}, a["cover"])["D"]
        ssl = _ssl_run(rc.get("init", ""))
        probe = ssl["probe"]
        rows.append({"run": d.name, "unlabeled_frames": ssl["unlabeled"], "views": ssl["views"],
                     "label_fraction": rc["label_fraction"], "seed": int(rc.get("seed", 0)),
                     "labelled_crops": max(1, int(round(rc["label_fraction"] * n_train))),
                     "steps": rc["steps"], "mpjpe_px": t["mpjpe"], "pck03": t["pck"],
                     "probe_mpjpe_px": None if probe is None else probe["backbone"]["mpjpe_px"]["all"],
                     "probe_baselines": None if probe is None else {
                         k: probe[k]["mpjpe_px"]["all"] for k in ("random_init", "input")}})
    rows.sort(key=_table3_order)
    return {"rows": rows, "seeds": table3_seeds(rows)} if rows else {}


def _table3_order(r: dict) -> tuple:
    """Table 3's row order: by label fraction (most first), unlabeled crops, mirrored views
    before unmirrored, label draw."""
    return -r["label_fraction"], r["unlabeled_frames"], -(r["views"] or {}).get("flip_prob", 1.0), r["seed"], r["run"]


TABLE3_ROW_KEYS = ("run", "unlabeled_frames", "views", "label_fraction", "seed", "labelled_crops", "steps",
                   "mpjpe_px", "pck03", "probe_mpjpe_px", "probe_baselines")


def merge_table3(paths: list) -> tuple[dict, str]:
    """Table 3 from several `table3.json` files (reproduce.py's `--part`s each write the rows
    of their own fine-tunes): the rows of all, in Table 3's order, and `table3_seeds` over
    them, so that a start is paired with scratch although the two ran in different parts.
    No run is evaluated again: the rows are the files' numbers. Returns `(table, data tag)`.
    Refused with a ValueError (naming the files): a file that is not such a table, tables on
    different data, one run name in two files, and a label fraction whose rows differ in
    their steps or labelled crops (the block would compare unequal fine-tunes)."""
    if not paths:
        raise ValueError("merge_table3: no table3.json files given")
    rows, tags, where = [], {}, {}
    for path in map(Path, paths):
        if not path.is_file():
            raise FileNotFoundError(f"merge_table3: no file {path} (a table3.json of evaluate.paper)")
        try:
            t = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"merge_table3: {path} is not JSON ({e})") from None
        if not isinstance(t, dict) or not isinstance(t.get("rows"), list) or not isinstance(t.get("data"), str):
            raise ValueError(f"merge_table3: {path} is not a table3.json: expected an object with 'data' (a string) "
                             "and 'rows' (a list)")
        for r in t["rows"]:
            missing = [k for k in TABLE3_ROW_KEYS if not isinstance(r, dict) or k not in r]
            if missing:
                raise ValueError(f"merge_table3: a row of {path} lacks {missing} (expected the keys "
                                 f"{list(TABLE3_ROW_KEYS)})")
            for k in ("mpjpe_px", "pck03"):
                v = r[k]
                if (not isinstance(v, dict) or "all" not in v
                        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)
                                   for x in v.values())):
                    raise ValueError(f"merge_table3: row {r['run']} of {path}: {k} must map 'all' and each cover to "
                                     f"a finite number, got {v!r}")
            if rows and set(r["mpjpe_px"]) != set(rows[0]["mpjpe_px"]):
                raise ValueError(f"merge_table3: row {r['run']} of {path} has the covers {sorted(r['mpjpe_px'])}, "
                                 f"row {rows[0]['run']} {sorted(rows[0]['mpjpe_px'])}")
            if r["run"] in where:
                raise ValueError(f"merge_table3: run {r['run']} is in both {where[r['run']]} and {path}")
            where[r["run"]] = path
            rows.append({k: r[k] for k in TABLE3_ROW_KEYS})
        tags[t["data"]] = path
    if len(tags) > 1:
        raise ValueError("merge_table3: the tables are on different data: "
                         + "; ".join(f"{p}: {tag}" for tag, p in tags.items()))
    if not rows:
        raise ValueError(f"merge_table3: no rows in {', '.join(map(str, paths))}")
    blocks: dict = {}  # label fraction -> (steps, labelled crops) -> the first run of that kind
    for r in rows:
        blocks.setdefault(r["label_fraction"], {}).setdefault((r["steps"], r["labelled_crops"]), r["run"])
    for frac, kinds in blocks.items():
        if len(kinds) > 1:
            raise ValueError(f"merge_table3: at {100 * frac:g}% of the labels the rows differ in (steps, labelled "
                             "crops): " + ", ".join(f"{run} {k}" for k, run in kinds.items()))
    rows.sort(key=_table3_order)
    return {"rows": rows, "seeds": table3_seeds(rows)}, next(iter(tags))


def table3_seeds(rows: list[dict]) -> list[dict]:
    """Table 3's starts fine-tuned on several label draws (`seed`: which crops are labelled),
    per label fraction: the draws, each draw's all-crop 2D MPJPE px, their mean and standard
    deviation (ddof 1), and, against the start from scratch on the same draws (paired), each
    draw's difference (this start minus scratch; negative: better) and on how many draws this
    start is better. A start on one draw only is left out. `rows`: `evaluate_table3`'s."""
    def start(r):
        v = r["views"]
        return r["unlabeled_frames"], None if v is None else (v["flip_prob"], v["crop_scale_min"])

    groups: dict = {}
    for r in rows:
        g = groups.setdefault((r["label_fraction"], start(r)), {})
        if r["seed"] in g:
            raise ValueError(f"Table 3: two runs of one start on label draw {r['seed']}: {g[r['seed']]['run']} "
                             f"and {r['run']}")
        g[r["seed"]] = r
    out = []
    for (frac, st), g in groups.items():
        if len(g) < 2:
            continue
        seeds = sorted(g)
        err = [float(g[k]["mpjpe_px"]["all"]) for k in seeds]
        e = {"label_fraction": frac, "unlabeled_frames": st[0], "views": g[seeds[0]]["views"], "seeds": seeds,
             "mpjpe_px": err, "mean_px": float(np.mean(err)), "sd_px": float(np.std(err, ddof=1)),
             "minus_scratch_px": None, "better_than_scratch": None}
        base = groups.get((frac, (0, None)), {})
        if st != (0, None) and all(k in base for k in seeds):
            diff = [x - float(base[k]["mpjpe_px"]["all"]) for x, k in zip(err, seeds)]
            e["minus_scratch_px"], e["better_than_scratch"] = diff, int(sum(d < 0 for d in diff))
        out.append(e)
    return out


def write_table3(t3: dict, out: Path, data: Path | None = None, tag: str | None = None) -> None:
    """`out/table3.md/json` from `evaluate_table3`'s or `merge_table3`'s table; `tag` (what the
    figures are on) from `data`'s root unless given."""
    tag = _data_tag(data) if tag is None else tag
    rows = t3["rows"]
    covers = [c for c in COVERS if c in rows[0]["mpjpe_px"]]
    lines = [f"# Table 3: SimSiam pretraining data against the depth detector's 2D MPJPE ({tag})", "",
             "Each block fine-tunes the depth detector on the same labelled training crops for the same steps, from a "
             "SimSiam backbone pretrained on that many unlabeled depth crops of patients (0: from scratch); danaLab "
             "test split, depth-frame px. `views`: how each SimSiam view was cut, the probability it was mirrored "
             "and the range of the crop's area. `label draw`: the fine-tune's seed, which picks the labelled crops "
             "(the same crops for every start on one draw). `probe px`: the backbone's k-NN probe on the validation "
             "crops (`train.probe`; lower is better) before fine-tuning. The paper's Table 3 is on real SLP with "
             "256 x 256 input.", ""]
    for frac in sorted({r["label_fraction"] for r in rows}, reverse=True):
        block = [r for r in rows if r["label_fraction"] == frac]
        base = next((r["probe_baselines"] for r in block if r["probe_baselines"]), None)
        lines += [f"## {100 * frac:g}% of the labels: {block[0]['labelled_crops']} crops, {block[0]['steps']} steps", "",
                  "| unlabeled crops | views | label draw | all px | " + " | ".join(f"{c} px" for c in covers)
                  + " | PCK@0.3 (14 joints) | probe px |",
                  "|---" * (6 + len(covers)) + "|"]
        for r in block:
            probe = "" if r["probe_mpjpe_px"] is None else f"{r['probe_mpjpe_px']:.2f}"
            v = r["views"]
            views = "" if v is None else f"mirrored {v['flip_prob']:g}, {100 * v['crop_scale_min']:g}-100% crops"
            lines.append(f"| {r['unlabeled_frames']} | {views} | {r['seed']} | {r['mpjpe_px']['all']:.2f} | "
                         + " | ".join(f"{r['mpjpe_px'][c]:.2f}" for c in covers)
                         + f" | {100 * r['pck03']['all']:.1f} | {probe} |")
        if base:
            lines += ["", f"The probe's baselines: the raw input {base['input']:.2f} px, a random initialisation "
                          f"{base['random_init']:.2f} px."]
        for e in (e for e in t3.get("seeds", []) if e["label_fraction"] == frac):
            v = e["views"]
            who = "from scratch" if v is None else (f"from {e['unlabeled_frames']} crops (mirrored {v['flip_prob']:g}, "
                                                    f"{100 * v['crop_scale_min']:g}-100% crops)")
            text = (f"Over label draws {', '.join(map(str, e['seeds']))}: {who} {e['mean_px']:.2f} px on average "
                    f"(standard deviation {e['sd_px']:.2f})")
            if e["minus_scratch_px"] is not None:
                m = float(np.mean(e["minus_scratch_px"]))
                text += (f", on the same draws {abs(m):.2f} px {'below' if m < 0 else 'above'} scratch on average "
                         f"(this start minus scratch, per draw: {', '.join(f'{d:+.2f}' for d in e['minus_scratch_px'])}"
                         f"), below it on {e['better_than_scratch']} of {len(e['seeds'])}")
            lines += ["", text + "."]
        lines.append("")
    save_table(out, "table3", {"data": tag, **t3}, lines)


def write_regressor_table(reg: dict, out: Path, data: Path) -> None:
    tag = _data_tag(data)
    lines = [f"# The mesh regressor alone, mm ({tag})", "",
             "MPJPE (hips' midpoint aligned), PA-MPJPE over the 14 keypoints, PVE-T-SC. Held-out pairs: the "
             "run's own `eval_pairs` of `eval_seed`, their heatmaps clean (the upper bound) or drawn with the "
             "training augmentation (jitter, dropout, swaps, outliers, amplitude and width). danaLab and simLab test: "
             "the crops' heatmaps drawn from the true and the RGBD keypoints. The last column is the PVE-T-SC of "
             "the mean shape (betas = 0), what no shape estimate scores. The paper: PA-MPJPE 77.3 and "
             "PVE-T-SC 13.3 on SLP from RGBD.", ""]
    for run, rows in reg.items():
        lines += [f"## {run}: {REGRESSOR_RUNS[run]}", "",
                  "| input | MPJPE | PA-MPJPE | PVE-T-SC | PVE-T-SC of the mean shape |", "|---|---|---|---|---|"]
        for name, r in rows.items():
            lines.append(f"| {name} | " + " | ".join(f"{r[m]['all']:.1f}" for m in
                                                     (*MESH_METRICS, "mean_shape_pve_t_sc_mm")) + " |")
        lines.append("")
    save_table(out, "regressor", {"data": tag, "results": reg}, lines)


def _data_tag(data: Path) -> str:
    """What the figures are on: synthetic (a synth.json beside the labs) or the SLP folder."""
    return "synthetic SLP, rendered by patient-jax synth-slp" if (data / "synth.json").is_file() else f"SLP at {data}"


def write_tables(results: dict, out: Path, data: Path, runs: Path) -> None:
    tag = _data_tag(data)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# Table 1 / 2A: 2D MPJPE on {tag}", "",
             "Per joint, " + ("the joints the labels flag visible" if any(r.get("joints") == "visible only"
                                                                         for r in results.values())
                              else "all 14 joints") + "; px in the depth frame, cm at the depth under each true joint. "
             "The paper's figures (real SLP, 256 x 256 input) are "
             + ", ".join(f"{m} {v}" for m, v in PAPER_T1.items()) + " px.", ""]
    for lab, res in results.items():
        covers = [c for c in COVERS if c in res["px"]["RGB"]["mpjpe"]]
        lines += [f"## {lab} test ({res['examples']} crops; RGB better on {res['rgb_better_fraction']:.2f} of them "
                  f"and on {res['rgb_better_joints']:.2f} of the joints, mean learned score "
                  f"{res['mean_learned_score']:.2f})", "",
                  "| method | all px | " + " | ".join(f"{c} px" for c in covers) + " | all cm | "
                  + " | ".join(f"{c} cm" for c in covers) + " |",
                  "|---" * (3 + 2 * len(covers)) + "|"]
        for m in METHODS:
            px, cm = res["px"][m]["mpjpe"], res["cm"][m]["mpjpe"]
            lines.append(f"| {m} | {px['all']:.2f} | " + " | ".join(f"{px[c]:.2f}" for c in covers)
                         + f" | {cm['all']:.2f} | " + " | ".join(f"{cm[c]:.2f}" for c in covers) + " |")
        sc = res["score_by_cover"]
        lines += ["", "The learned score against the better branch (RGB better: its mean error over the joints is "
                      "lower; picks: the score's side of 0.5 agrees):", "",
                  "| cover | crops | RGB better | mean score | picks the better branch |", "|---|---|---|---|---|"]
        lines += [f"| {c} | {g['crops']} | {100 * g['rgb_better']:.1f}% | {g['mean_score']:.2f} | "
                  f"{100 * g['picks_better']:.1f}% |" for c, g in sc.items()]
        lines.append("")
    save_table(out, "table1_2a", {"data": tag, "runs": str(runs), "results": results}, lines)
    limbs = KEYPOINT_NAMES[:LIMB_JOINTS]
    t4 = {lab: {m: {**{j: 100 * res["px"][m]["pck_joint"][j] for j in limbs},
                    "mean": 100 * float(np.mean([res["px"][m]["pck_joint"][j] for j in limbs]))}
                for m in ("RGB", "D", "RGBD")} for lab, res in results.items()}
    lines = [f"# Table 4: PCK@0.3 (torso) per joint, % ({tag})", "",
             f"The paper's Table 4 joints: the {LIMB_JOINTS} limb joints (not the neck and head top); `mean (12)` is "
             "their mean. The paper's RGBD mean on SLP is 97.9.", ""]
    for lab, rows in t4.items():
        lines += [f"## {lab} test", "", "| method | " + " | ".join(limbs) + f" | mean ({LIMB_JOINTS}) |", "|---" * (len(limbs) + 2) + "|"]
        for m, row in rows.items():
            lines.append(f"| {m} | " + " | ".join(f"{row[j]:.1f}" for j in limbs) + f" | {row['mean']:.1f} |")
        lines.append("")
    save_table(out, "table4", {"data": tag, "pck03_percent": t4}, lines)


def write_table2b(mesh: dict, out: Path, data: Path) -> None:
    tag = _data_tag(data)
    lines = [f"# Table 2B: the mesh from the regressor fed each input, mm ({tag})", "",
             "3D MPJPE (hips' midpoint aligned) and PA-MPJPE over the 14 keypoints, PVE-T-SC of the "
             "shape. The regressor sees heatmaps drawn from the keypoints in the pairs' crop, each "
             "Gaussian at the amplitude predict gives it from its heatmaps' confidence (1 for the true "
             "keypoints and for a regressor trained without measured noise). "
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
    save_table(out, "table2b", {"data": tag, "results": mesh}, lines)


def write_pictures(keep: dict, out: Path, scale: int = 3) -> list[Path]:
    """Per lab: `overlays_<lab>.png` (per cover, the first crop: true keypoints green, RGBD
    red, on depth and RGB, then each branch's own), `score_hist_<lab>.png` (the learned
    fusion score per cover) and `worst8_<lab>.png` (the 8 crops of largest RGBD error)."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the backend

    written = []
    for lab, k in keep.items():
        a = k["arrays"]
        S = a["rgb"].shape[1]
        crop = {m: to_crop(k["xy"][m], a["box"], S) * scale + (scale - 1) / 2 for m in ("RGB", "D", "RGBD")}
        gt = to_crop(a["joints_frame"], a["box"], S) * scale + (scale - 1) / 2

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


def weak_K(cam: np.ndarray, pair_box: np.ndarray, h: int, box: np.ndarray, size: int, focal: float = 1e4):
    """The weak-perspective camera `cam = (s, tx, ty)` on the pairs' `h`-px crop at
    `pair_box` (frame px) as a near-orthographic pinhole (`focal` in heatmap px) into the depth
    crop at `box`: `(K [3, 3], translation [3])` for the pelvis-relative mesh."""
    t = np.array([cam[1], cam[2], 2 * focal / (h * cam[0])])
    c = h / 2 - 0.5
    K_h = np.array([[focal, 0, c], [0, focal, c], [0, 0, 1]])
    g = pair_box[2] / h  # heatmap px -> frame px
    to_frame = np.array([[g, 0, 0.5 * g + pair_box[0]], [0, g, 0.5 * g + pair_box[1]], [0, 0, 1]])
    return crop_K(to_frame @ K_h, box, size), t


def write_mesh_pictures(keep: dict, out: Path, faces: np.ndarray, body, scale: int = 3) -> list[Path]:
    """`meshes_<lab>.png`: per cover, the first test crop: RGB, the true mesh over the depth
    crop (green), the regressor's mesh from the RGBD keypoints over it (red, placed by its
    weak-perspective camera), with its PA-MPJPE."""
    written = []
    for lab, k in keep.items():
        m = k.get("mesh", {}).get("regressor")
        if m is None:
            continue
        a, tr, p = k["arrays"], m["truth"], m["pred"]
        S = a["rgb"].shape[1]
        T = S * scale
        rows = []
        for ci, c in enumerate(COVERS):
            idx = np.flatnonzero(a["cover"] == ci)
            if not len(idx):
                continue
            i = int(idx[0])
            v_true = np.asarray(smpl.forward(body, tr["betas"][i], tr["pose"][i], tr["transl"][i]).vertices)
            v_true = v_true @ tr["R"][i].T + tr["t"][i]
            dep = cv2.resize(depth_image(a["depth"][i, ..., 0]), (T, T), interpolation=cv2.INTER_NEAREST)
            rgb = cv2.resize(np.ascontiguousarray(a["rgb"][i][..., ::-1]), (T, T))
            K_true = crop_K(tr["K"][i], a["box"][i], S)
            K_pred, t_pred = weak_K(np.asarray(p["cam"][i]), m["box"][i], m["heatmap_size"], a["box"][i], S)
            tiles = [label(rgb, f"{lab} {c}")]
            for verts, K, col, text in ((v_true, K_true, (120, 220, 120), "true mesh"),
                                        (np.asarray(p["vertices"][i]) + t_pred, K_pred, (110, 110, 235),
                                         f"from RGBD kp: PA {m['per']['pa_mpjpe_mm'][i]:.0f} mm")):
                r = render_mesh_camera(verts, faces, K, T, scale=scale, color=col)
                mask = np.any(r != 255, -1, keepdims=True)
                over = np.where(mask, (0.35 * dep + 0.65 * r).astype(np.uint8), dep)
                tiles.append(label(over, text, (255, 255, 255)))
            rows.append(np.concatenate(tiles, 1))
        if rows:
            path = out / f"meshes_{lab}.png"
            cv2.imwrite(str(path), np.concatenate(rows, 0))
            written.append(path)
    return written


PARTS = ("keypoints", "table3")  # run_evaluation's parts: Tables 1/2A/4/2B, the regressor and pictures; Table 3


def run_evaluation(runs, data, out, batch: int = 32, visible_only: bool = False, log=print,
                   parts=PARTS) -> list[str]:
    """Every table and picture of the module docstring from the runs under `runs` on the
    SLP-layout root `data`, into `out`; `log` gets the headline figures. `parts`: a subset of
    `PARTS` ("table3" alone needs only the `table3/` runs; with both, a `runs` without any of
    rgb/, depth/ and fusion/ evaluates Table 3 only, as a part of reproduce.py's plan). Returns the files written (names
    under `out`)."""
    runs, data, out = Path(runs), Path(data), Path(out)
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        raise ValueError(f"evaluate: parts must be a non-empty subset of {PARTS}, got {tuple(parts)}")
    res, keep, pics, written = {}, {}, [], []
    detectors = [runs / n / "config.json" for n in ("rgb", "depth", "fusion")]
    if "keypoints" in parts and len(parts) > 1 and not any(f.is_file() for f in detectors):
        # a part of reproduce.py's plan that trains Table 3's runs only (`--part`)
        print(f"evaluate: no detector runs under {runs} (rgb/, depth/, fusion/): Tables 1, 2A, 4, 2B and the "
              "regressor skipped", file=sys.stderr)
        parts = tuple(p for p in parts if p != "keypoints")
    if "keypoints" in parts:
        res, keep = evaluate_keypoints(runs, data, out, batch, visible_only=visible_only)
    mesh, reg = {}, {}
    has_regressor = (runs / "regressor" / "config.json").is_file()
    if "keypoints" in parts and has_regressor:  # Table 2B and the regressor read the keypoints part's outputs
        mesh = evaluate_meshes(runs, data, keep, batch)
        reg = evaluate_regressor_alone(runs, data, keep, batch)
    elif "keypoints" in parts:
        print(f"evaluate: no regressor run at {runs / 'regressor'}: Table 2B skipped", file=sys.stderr)
    t3 = evaluate_table3(runs, data, out, batch) if "table3" in parts else {}
    if not t3 and "table3" in parts:
        if parts == ("table3",):
            raise FileNotFoundError(f"no Table 3 runs under {runs / 'table3'} (reproduce.py's scarce_*)")
        print(f"evaluate: no runs under {runs / 'table3'} (reproduce.py's scarce_*): Table 3 skipped",
              file=sys.stderr)
    if res:
        write_tables(res, out, data, runs)
        pics = write_pictures(keep, out)
        written = ["table1_2a.md", "table4.md"]
    if mesh:
        write_table2b(mesh, out, data)
        body = load_regressor(runs / "regressor")[1]
        pics += write_mesh_pictures(keep, out, np.asarray(body.faces), body)
        written.append("table2b.md")
        for lab, r in mesh.items():
            log(f"{lab}: PA-MPJPE mm " + ", ".join(f"{m} {r[m]['pa_mpjpe_mm']['all']:.1f}" for m in r))
    if reg:
        write_regressor_table(reg, out, data)
        written.append("regressor.md")
    if t3:
        write_table3(t3, out, data)
        written.append("table3.md")
        log("Table 3: D MPJPE px " + ", ".join(f"{100 * r['label_fraction']:g}% labels, {r['unlabeled_frames']} crops {r['mpjpe_px']['all']:.2f}"
                                               for r in t3["rows"]))
    for lab, r in res.items():
        log(f"{lab}: 2D MPJPE px " + ", ".join(f"{m} {r['px'][m]['mpjpe']['all']:.2f}" for m in METHODS))
    log(f"-> {out}/" + ", ".join(written) + " (and .json), " + ", ".join(p.name for p in pics))
    return written + [p.name for p in pics]


def main(argv=None) -> int:
    """`python experiments/evaluate.py` (and `python -m patient_jax.evaluate.paper`)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="out/runs", help="folder of the training runs (rgb/, depth/, fusion/)")
    p.add_argument("--data", default="out/slp", help="SLP-layout root (danaLab/ and/or simLab/)")
    p.add_argument("--out", default="out/eval")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--visible-only", action="store_true",
                   help="2D tables over the joints the labels flag visible (default: all 14, as SLP labels "
                        "occluded joints too)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--only", choices=PARTS, default=None,
                       help="one part: keypoints (Tables 1/2A/4, 2B, the regressor, the pictures) or table3")
    which.add_argument("--merge-table3", nargs="+", default=None, metavar="TABLE3_JSON",
                       help="no evaluation: Table 3 into --out from the table3.json files of several runs of this "
                            "tool (reproduce.py's parts), its label draws paired across them")
    a = p.parse_args(argv)
    try:
        if a.merge_table3:
            t3, tag = merge_table3(a.merge_table3)
            write_table3(t3, Path(a.out), tag=tag)
            n = len(a.merge_table3)
            print(f"Table 3 from {n} file{'s' * (n != 1)}, {len(t3['rows'])} rows -> {a.out}/table3.md (and .json)")
            return 0
        run_evaluation(a.runs, a.data, a.out, a.batch, a.visible_only, parts=(a.only,) if a.only else PARTS)
    except (FileNotFoundError, ValueError) as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
