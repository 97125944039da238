"""The `patient-jax` command line.

    patient-jax demo [--model PATH] [--out DIR]   the main job on the embedded defaults
    patient-jax info --model PATH                 summary of a body model file
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _load_model(spec: str):
    import smpl

    if spec == "random":
        from smpl.testing import random_model
        return random_model(), "random SMPL-sized model (not a body; for speed and API checks)"
    return smpl.load(spec), spec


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="patient-jax", description="3D patient modeling in JAX")
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("demo", help="the main job on the embedded defaults")
    d.add_argument("--model", default="random", help="body model: an SMPL .pkl/.npz file, or 'random'")
    d.add_argument("--out", default="out/demo", help="output folder")
    d.add_argument("--n", type=int, default=256, help="number of bodies to pose")
    d.add_argument("--meshes", type=int, default=4, help="number of meshes to write")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(fn=cmd_demo)

    i = sub.add_parser("info", help="summary of a body model file")
    i.add_argument("--model", required=True)
    i.set_defaults(fn=cmd_info)

    args = p.parse_args(argv)
    try:
        return args.fn(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"patient-jax {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
