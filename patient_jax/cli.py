"""The `patient-jax` command line.

    patient-jax demo [--model open] [--out DIR]   the main job on the embedded defaults
    patient-jax body [--model open] [--out DIR]   pictures and meshes of the body model
    patient-jax synth-pairs [--n 16] [--out DIR]  a PNG grid of synthetic training pairs
    patient-jax info [--model open]               summary of a body model file
    patient-jax predict (--rgb IMG --depth D [--intrinsics K] | --slp ROOT --subject N --frame F --cover C)
                        [--weights synthetic-small|BUNDLE] --out DIR     keypoints, score and mesh of a frame
    patient-jax bundle --runs DIR | --rgb R --depth D --fusion F --regressor G, --out FILE.npz
                                                  training runs -> one predict bundle
    patient-jax quickstart [--out DIR] [--train]  render held-out scenes, predict, evaluate, REPORT.md
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path


def _load_model(spec: str):
    import smpl

    if spec == "random":
        from smpl.testing import random_model
        return random_model(), "random SMPL-sized model (not a body; for speed and API checks)"
    return smpl.load(spec), spec


def lying_pose():
    """A supine pose on a table (Y up): body along -Z, face up, arms down by the sides,
    knees slightly bent, head turned a little. [24, 3] axis-angle."""
    import numpy as np

    from smpl.model import SMPL_JOINT_NAMES as N

    p = np.zeros((24, 3))
    p[0] = [-np.pi / 2, 0, 0]
    p[N.index("L_Shoulder")] = [0, 0, -1.2]
    p[N.index("R_Shoulder")] = [0, 0, 1.2]
    p[N.index("L_Elbow")] = [0, -0.3, 0]
    p[N.index("R_Elbow")] = [0, 0.3, 0]
    p[N.index("L_Hip")] = [-0.25, 0, 0.05]
    p[N.index("R_Hip")] = [-0.25, 0, -0.05]
    p[N.index("L_Knee")] = [0.45, 0, 0]
    p[N.index("R_Knee")] = [0.45, 0, 0]
    p[N.index("Head")] = [0, 0.35, 0]
    return p


def cmd_body(args) -> int:
    """Renders (front, side) and meshes of the mean body, +-2 sigma of the first
    three shape components, the T-pose and a lying pose."""
    import cv2
    import numpy as np
    from tqdm import tqdm

    import smpl
    from patient_jax.viz import label, render_mesh

    model, src = _load_model(args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    S = model.num_betas
    zero = np.zeros((model.num_joints, 3))
    cases = [("mean", np.zeros(S), zero, ("front", "side"))]
    for k in range(min(3, S)):
        for sgn in (-2, 2):
            b = np.zeros(S)
            b[k] = sgn
            cases.append((f"beta{k}{'+' if sgn > 0 else '-'}2", b, zero, ("front", "side")))
    cases.append(("tpose", np.zeros(S), zero, ("front", "top")))
    cases.append(("lying", np.zeros(S), lying_pose(), ("top", "side")))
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
            img = render_mesh(v, model.faces, view, args.size, bounds=(centre, half))
            path = out / f"{name}_{view}.png"
            cv2.imwrite(str(path), img)
            files.append(str(path))
            row.append(label(img, f"{name} ({view})"))
        tiles.append(np.concatenate(row, 1))
        results[name] = {"height_m": float(np.ptp(v[:, 1])) if name != "lying" else float(np.ptp(v[:, 2])),
                         "betas": np.asarray(b).tolist()}
    # contact sheet: two cases per row
    rows = [np.concatenate(tiles[i:i + 2] + ([np.full_like(tiles[0], 255)] if i + 1 >= len(tiles) else []), 1)
            for i in range(0, len(tiles), 2)]
    sheet = out / "bodies.png"
    cv2.imwrite(str(sheet), np.concatenate(rows, 0))
    files.append(str(sheet))
    (out / "bodies.json").write_text(json.dumps({"model": src, "bodies": results, "files": files}, indent=2))
    print(f"wrote {len(files)} files (renders, meshes, bodies.png contact sheet, bodies.json) to {out}")
    return 0


def cmd_synth_pairs(args) -> int:
    """A PNG grid of synthetic training pairs: input heatmaps with the clean 2D
    skeleton, and the posed mesh seen from the pair's (crop) camera."""
    import cv2
    import jax
    import numpy as np
    from tqdm import tqdm

    import data_synth as ds
    import smpl
    from patient_jax.viz import heatmap_overlay, label, render_mesh_camera

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    model, src = _load_model(args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = ds.PairConfig()
    b = jax.tree_util.tree_map(np.asarray, ds.sample_pairs(jax.random.PRNGKey(args.seed), model, cfg, args.n))
    verts = np.asarray(smpl.forward(model, b["betas"], b["pose"], b["transl"]).vertices)
    size = args.size
    tiles = []
    for i in tqdm(range(args.n), desc="drawing pairs"):
        left = heatmap_overlay(b["heatmaps"][i], b["keypoints2d"][i], b["visible"][i], size)
        vc = verts[i] @ b["cam_R"][i].T + b["cam_t"][i]
        right = render_mesh_camera(vc, model.faces, b["cam_K"][i], size, scale=size / cfg.heatmap_size)
        names = ["supine", "left lateral", "right lateral", "prone"]
        lying = names[b["lying"][i]] if b["lying"][i] >= 0 else "bank"
        tiles.append(np.concatenate([label(left, f"#{i} {lying}"), right], 1))
    cols = 4 if args.n >= 4 else args.n
    blank = np.full_like(tiles[0], 255)
    while len(tiles) % cols:
        tiles.append(blank)
    grid = np.concatenate([np.concatenate(tiles[r:r + cols], 1) for r in range(0, len(tiles), cols)], 0)
    path = out / "pairs.png"
    cv2.imwrite(str(path), grid)
    np.savez_compressed(out / "pairs.npz", **b)
    (out / "pairs.json").write_text(json.dumps({"model": src, "n": args.n, "seed": args.seed,
                                                "visible_fraction": float(b["visible"].mean()),
                                                "files": [str(path), str(out / "pairs.npz")]}, indent=2))
    print(f"wrote {path} ({args.n} pairs), pairs.npz and pairs.json to {out}")
    return 0


def cmd_synth_slp(args) -> int:
    """Synthetic RGB-D patient scenes in the SLP layout, plus a contact sheet."""
    import cv2
    import numpy as np

    from data_synth import scene as S
    from data_synth.slp import write_slp

    ids = parse_subjects(str(args.subjects))
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    model, src = _load_model(args.model)
    out = Path(args.out)
    summary = write_slp(out, model, ids, args.frames, seed=args.seed, lab=args.lab)
    sheet = contact_sheet(out / args.lab, summary["subjects"][: args.sheet_subjects], frame=1)
    cv2.imwrite(str(out / "contact_sheet.png"), sheet)
    print(f"wrote {len(ids)} subjects ({ids[0]}..{ids[-1]}) x {args.frames} frames x {len(S.COVERS)} covers "
          f"({src}) to {out / args.lab}, and {out / 'contact_sheet.png'}")
    return 0


def parse_subjects(spec: str) -> list[int]:
    """`--subjects`: a count `N` (ids 1..N), or ids and ranges like `91-102` or `1-30,91-102`."""
    spec = spec.strip()
    try:
        if re.fullmatch(r"\d+", spec):
            n = int(spec)
            if n < 1:
                raise ValueError
            return list(range(1, n + 1))
        ids = []
        for part in spec.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if not m:
                raise ValueError
            lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
            if lo < 1 or hi < lo:
                raise ValueError
            ids.extend(range(lo, hi + 1))
    except ValueError:
        raise ValueError(f"--subjects must be a count >= 1 or ids/ranges like '91-102' or '1-30,91-102', "
                         f"got {spec!r}") from None
    if len(set(ids)) != len(ids):
        raise ValueError(f"--subjects lists a subject twice: {spec!r}")
    return ids


def contact_sheet(labdir: Path, subjects, frame: int = 1, height: int = 384):
    """One row per subject: RGB and depth for uncover, cover1, cover2 (BGR uint8)."""
    import cv2
    import numpy as np

    from data_synth.slp import depth_to_png
    from patient_jax.viz import label

    rows = []
    for s in subjects:
        tiles = []
        for c in ("uncover", "cover1", "cover2"):
            rgb = cv2.imread(str(labdir / f"{s:05d}" / "RGB" / c / f"image_{frame:06d}.png"))
            dep = depth_to_png(np.load(labdir / f"{s:05d}" / "depthRaw" / c / f"{frame:06d}.npy"))
            if rgb is None:
                raise FileNotFoundError(f"missing RGB image for subject {s}, {c}, frame {frame} under {labdir}")
            for n, im in enumerate((rgb, dep)):
                im = cv2.resize(im, (int(round(im.shape[1] * height / im.shape[0])), height),
                                interpolation=cv2.INTER_AREA)
                tiles.append(label(im, f"{s:05d} {c}") if n == 0 else im)
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate(rows, 0)


def cmd_info(args) -> int:
    model, src = _load_model(args.model)
    print(f"{src}: {model}")
    print("joints:", ", ".join(f"{i}:{n}(parent {p})" for i, (n, p) in enumerate(zip(model.joint_names, model.parents))))
    return 0


def cmd_demo(args) -> int:
    import jax
    import numpy as np
    from tqdm import tqdm

    import smpl

    model, src = _load_model(args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"model: {src}: {model}")
    key = jax.random.PRNGKey(args.seed)
    kb, kp = jax.random.split(key)
    n = args.n
    betas = jax.random.normal(kb, (n, model.num_betas))
    pose = 0.25 * jax.random.normal(kp, (n, model.num_joints, 3))
    fwd = jax.jit(smpl.forward)
    t0 = time.perf_counter()
    res = fwd(model, betas, pose)
    res.vertices.block_until_ready()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = fwd(model, betas, pose)
    res.vertices.block_until_ready()
    t_run = time.perf_counter() - t0
    meshes = []
    for i in tqdm(range(min(n, args.meshes)), desc="writing meshes"):
        meshes.append(str(smpl.save_mesh(out / f"body_{i:03d}.ply", res.vertices[i], model)))
    if args.model != "random":
        cmd_body(argparse.Namespace(model=args.model, out=str(out / "body"), size=384))
    if args.pairs > 0:  # synthetic training pairs for the mesh regressor
        cmd_synth_pairs(argparse.Namespace(model=args.model, n=args.pairs, out=str(out / "pairs"), size=192,
                                           seed=args.seed))
    if args.scenes > 0:  # synthetic RGB-D scenes in the SLP layout
        cmd_synth_slp(argparse.Namespace(model=args.model, subjects=str(args.scenes), frames=2, out=str(out / "slp"),
                                         lab="danaLab", seed=args.seed, sheet_subjects=4))
    summary = {
        "model": src,
        "num_bodies": n,
        "compile_s": t_compile,
        "forward_samples_per_s": n / t_run,
        "meshes": meshes,
        "joints": {name: np.asarray(res.joints[0, j]).round(5).tolist() for j, name in enumerate(model.joint_names)},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"posed {n} bodies ({n / t_run:,.0f} samples/s after a {t_compile:.1f} s compile); "
          f"wrote {len(meshes)} meshes and summary.json to {out}")
    return 0


def cmd_predict(args) -> int:
    import jax

    from patient_jax.frames import write_prediction
    from patient_jax.inference import load_pretrained, predict

    rgbd, K = _frame_input(args)
    params = load_pretrained(args.weights)
    t0 = time.perf_counter()
    pred = jax.block_until_ready(predict(params, rgbd, K))
    files = write_prediction(args.out, pred, rgbd, K, params.body, str(args.weights))
    print(f"predict ({time.perf_counter() - t0:.1f} s with the compile): score P(RGB more reliable) = "
          f"{float(pred.score):.2f}; wrote {files['json']}, {files['mesh']}, {files['overlay']}")
    return 0


def _frame_input(args):
    """The RGB-D frame and K of `predict`'s and `isocenter`'s input flags."""
    from patient_jax.frames import read_rgbd, slp_rgbd

    if bool(args.slp) == bool(args.rgb or args.depth):
        raise ValueError("give either --rgb IMG --depth DEPTH, or --slp ROOT --subject N --frame F --cover C")
    if args.slp:
        if args.subject is None or args.frame is None:
            raise ValueError("--slp needs --subject and --frame (and --cover, default uncover)")
        rgbd, K, _ = slp_rgbd(args.slp, args.subject, args.frame, args.cover, args.lab)
        if args.intrinsics:
            from patient_jax.frames import read_intrinsics
            K = read_intrinsics(args.intrinsics)
        return rgbd, K
    if not (args.rgb and args.depth):
        raise ValueError("--rgb and --depth go together")
    return read_rgbd(args.rgb, args.depth, args.intrinsics)


def cmd_isocenter(args) -> int:
    from patient_jax.fitting import RefineConfig
    from patient_jax.frames import read_depth
    from patient_jax.inference import load_pretrained
    from patient_jax.isocenter import load_calibration, run_isocenter, save_calibration, table_plane

    if bool(args.empty_depth) == bool(args.calibration):
        raise ValueError("give the table's calibration: --empty-depth DEPTH (an empty-table frame) or "
                         "--calibration FILE.json (a saved one)")
    rgbd, K = _frame_input(args)
    if args.empty_depth:
        table = table_plane(read_depth(args.empty_depth), K)
        if args.save_calibration:
            save_calibration(table, args.save_calibration)
    else:
        table = load_calibration(args.calibration)
    params = load_pretrained(args.weights)
    cfg = False if args.no_refine else RefineConfig(**({} if args.refine_steps is None else
                                                       {"steps": args.refine_steps}))
    d = run_isocenter(rgbd, K, params, table, args.protocol, args.out, args.isocenter_height, cfg, str(args.weights))
    print(f"isocenter {args.protocol}: thickness {d['thickness_m'] * 1000:.0f} mm, centre {d['centre_height_m'] * 1000:.0f} "
          f"mm above the table; move the table {d['table_move_m'] * 1000:+.0f} mm; wrote {args.out}/isocenter.json, "
          f"side_view.png, mesh.ply")
    return 0


def cmd_bundle(args) -> int:
    from patient_jax.inference import bundle_runs, load_bundle

    runs = {k: getattr(args, k) for k in ("rgb", "depth", "fusion", "regressor")}
    if args.runs:
        for k in runs:
            runs[k] = runs[k] or str(Path(args.runs) / k)
    missing = [k for k, v in runs.items() if not v]
    if missing:
        raise ValueError(f"bundle: no run given for {missing}; pass --runs DIR (with rgb/, depth/, fusion/, "
                         f"regressor/) or --{' --'.join(missing)}")
    path = bundle_runs(runs["rgb"], runs["depth"], runs["fusion"], runs["regressor"], args.out, args.dtype,
                       args.passes)
    p = load_bundle(path)
    print(f"bundle: {path} ({path.stat().st_size / 1e6:.1f} MB, {args.dtype}); config {p.config}")
    return 0


def cmd_quickstart(args) -> int:
    from patient_jax.quickstart import run_quickstart

    report = run_quickstart(args.out, weights=args.weights, subjects=args.subjects, frames=args.frames,
                            seed=args.seed, train=args.train, batch=args.batch, lab=args.lab, data=args.data,
                            refine=not args.no_refine)
    print(f"quickstart: the report is {report}")
    return 0


def _frame_flags(pr) -> None:
    pr.add_argument("--rgb", help="RGB image registered to the depth frame")
    pr.add_argument("--depth", help="depth map: .npy (metres or mm) or 16-bit .png (mm)")
    pr.add_argument("--intrinsics", help="the depth camera's K: .npy or a text file of 9 numbers (default SLP's)")
    pr.add_argument("--slp", help="an SLP-layout root (real SLP or patient-jax synth-slp)")
    pr.add_argument("--subject", type=int)
    pr.add_argument("--frame", type=int, help="1-based frame number")
    pr.add_argument("--cover", default="uncover", choices=("uncover", "cover1", "cover2"))
    pr.add_argument("--lab", default="danaLab", choices=("danaLab", "simLab"))
    pr.add_argument("--weights", default="synthetic-small", help="'synthetic-small' (shipped) or a bundle .npz")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="patient-jax", description="3D patient modeling in JAX")
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("demo", help="the main job on the embedded defaults")
    d.add_argument("--model", default="open",
                   help="body model: 'open' (shipped), an SMPL .pkl/.npz file, or 'random'")
    d.add_argument("--out", default="out/demo", help="output folder")
    d.add_argument("--n", type=int, default=256, help="number of bodies to pose")
    d.add_argument("--meshes", type=int, default=4, help="number of meshes to write")
    d.add_argument("--pairs", type=int, default=16, help="synthetic training pairs to draw (0: none)")
    d.add_argument("--scenes", type=int, default=2, help="subjects of synthetic SLP scenes, 2 frames each (0: none)")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(fn=cmd_demo)

    b = sub.add_parser("body", help="renders and meshes of the body model")
    b.add_argument("--model", default="open", help="'open', or an SMPL .pkl/.npz file")
    b.add_argument("--out", default="out/body", help="output folder")
    b.add_argument("--size", type=int, default=512, help="picture size in pixels")
    b.set_defaults(fn=cmd_body)

    sp = sub.add_parser("synth-pairs", help="a PNG grid of synthetic mesh-regressor training pairs")
    sp.add_argument("--model", default="open", help="'open', or an SMPL .pkl/.npz file")
    sp.add_argument("--n", type=int, default=16, help="number of pairs")
    sp.add_argument("--out", default="out/synth_pairs", help="output folder")
    sp.add_argument("--size", type=int, default=192, help="tile size in pixels")
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(fn=cmd_synth_pairs)

    sl = sub.add_parser("synth-slp", help="synthetic RGB-D patient scenes in the SLP layout")
    sl.add_argument("--model", default="open", help="'open', or an SMPL .pkl/.npz file")
    sl.add_argument("--subjects", default="2",
                    help="a count N (subjects 1..N) or ids/ranges, e.g. 91-102 (SLP's danaLab test split)")
    sl.add_argument("--frames", type=int, default=3, help="frames (poses) per subject, each in 3 covers")
    sl.add_argument("--out", default="out/slp", help="output folder (the SLP root)")
    sl.add_argument("--lab", default="danaLab", choices=("danaLab", "simLab"))
    sl.add_argument("--seed", type=int, default=0)
    sl.add_argument("--sheet-subjects", type=int, default=4, help="rows of the contact sheet")
    sl.set_defaults(fn=cmd_synth_slp)

    i = sub.add_parser("info", help="summary of a body model file")
    i.add_argument("--model", default="open")
    i.set_defaults(fn=cmd_info)

    pr = sub.add_parser("predict", help="keypoints, fusion score and mesh of one RGB-D frame")
    _frame_flags(pr)
    pr.add_argument("--out", default="out/predict", help="output folder")
    pr.set_defaults(fn=cmd_predict)

    io = sub.add_parser("isocenter", help="CT isocentering: a body part's thickness and the table move")
    _frame_flags(io)
    io.add_argument("--protocol", required=True, choices=("abdomen", "thorax", "head", "pelvis"))
    io.add_argument("--empty-depth", help="an empty-table depth frame (.npy or 16-bit .png) to calibrate from")
    io.add_argument("--calibration", help="a saved calibration (.json, --save-calibration writes one)")
    io.add_argument("--save-calibration", help="write the --empty-depth calibration to this .json")
    io.add_argument("--isocenter-height", type=float, default=0.15,
                    help="the isocentre's height above the table's current surface, metres")
    io.add_argument("--no-refine", action="store_true", help="measure predict's mesh without the depth refinement")
    io.add_argument("--refine-steps", type=int, help="refine's Adam steps (default RefineConfig's)")
    io.add_argument("--out", default="out/isocenter_frame", help="output folder")
    io.set_defaults(fn=cmd_isocenter)

    bu = sub.add_parser("bundle", help="training runs -> one predict bundle (.npz)")
    bu.add_argument("--runs", help="a folder with rgb/, depth/, fusion/ and regressor/ runs")
    for k in ("rgb", "depth", "fusion", "regressor"):
        bu.add_argument(f"--{k}", help=f"the {k} run folder (overrides --runs)")
    bu.add_argument("--out", required=True, help="the bundle file to write (.npz)")
    bu.add_argument("--dtype", default="float16", choices=("float16", "float32"), help="weight storage")
    bu.add_argument("--passes", type=int, default=2, choices=(1, 2), help="detector passes in predict")
    bu.set_defaults(fn=cmd_bundle)

    q = sub.add_parser("quickstart", help="render held-out scenes, predict, evaluate, write REPORT.md")
    q.add_argument("--out", default="out/quickstart", help="output folder")
    q.add_argument("--weights", default="synthetic-small", help="'synthetic-small' (shipped) or a bundle .npz")
    q.add_argument("--subjects", default="91-94", help="held-out danaLab subject ids to render (91-102: the test split)")
    q.add_argument("--frames", type=int, default=2, help="poses per subject, each under the 3 covers")
    q.add_argument("--seed", type=int, default=2026, help="scene seed (the training data used seed 0)")
    q.add_argument("--batch", type=int, default=8, help="frames per predict call")
    q.add_argument("--lab", default="danaLab", choices=("danaLab", "simLab"), help="simLab: the shifted domain")
    q.add_argument("--data", help="evaluate on this SLP-layout root's --subjects instead of rendering")
    q.add_argument("--train", action="store_true",
                   help="first train the whole pipeline at a tiny scale (about 10 min) and use its weights")
    q.add_argument("--no-refine", action="store_true", help="skip the depth refinement and the isocentering")
    q.set_defaults(fn=cmd_quickstart)

    args = p.parse_args(argv)
    try:
        return args.fn(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"patient-jax {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
