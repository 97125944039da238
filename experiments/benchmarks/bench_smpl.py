"""SMPL forward / forward+backward / joints throughput, against smplx when present.

    python experiments/benchmarks/bench_smpl.py --model SMPL_NEUTRAL.pkl
    python experiments/benchmarks/bench_smpl.py --model random   # SMPL-sized random model

Prints samples/s for `smpl.forward` (batch 1, 64, 256, 1024), forward+backward
at 256 (gradient of a loss on the vertices w.r.t. betas and pose), and
`smpl.joints` at 256 and 4096. When torch and smplx import, smplx runs on the
same file in the same process, the two implementations alternating
repetition by repetition, and the ratios (ours / smplx) are printed. The joints rows
compare against the same joints with the kinematic chain as the `lax.scan` over the joints
it replaced (`smpl.lbs.scan_chain`). Each figure is the median over the repetitions.
Results also go to --out as JSON.

Where the time goes (2 cores, batch 256, the random SMPL-sized model, 2026-12-22).
Forward: 28-38 ms a batch. The shape and pose blend is one [256, 217] x [217, 20670] matmul,
2.3 GFLOP: 15-17 ms (YNNPACK's dot, 135-150 GFLOP/s; the machine's matmul peak, measured at
2048^3, is 169 GFLOP/s; XLA's Eigen dot is slower here). The skinning loop takes 10-12 ms (24
joints x 12 multiply-adds per vertex and example, 1 GFLOP of elementwise work, at about a
third of the two cores' FMA peak); concatenating the shape and pose directions each call
3.5 ms (two products instead, one per set of directions, measured the same); writing the
blend out 1 ms; the chain under a millisecond. At both peaks the blend and the skinning would
take about 20 ms: against smplx's 2,200-3,100/s (80-115 ms) in the same runs, 4x is at or
beyond the roofline with dense skinning weights (the random model's vertices have up to 24
influences; smplx skins densely too).
Forward + backward adds the blend's transpose (2.3 GFLOP), the vertex cotangent's skinning
pass and the two contractions over the vertices for the transforms' cotangent (the outer
products g (x) (v, 1), [256 x 12, 6890], written once, then a [3072, 6890] x [24, 6890]
product, 1 GFLOP): 7.6 GFLOP, 45 ms at peak; it runs in 64-90 ms against smplx's
860-1,150/s.
Two fixes found with a `jax.profiler` trace (forward 1.25x faster and forward + backward
1.4x, A/B in one process against the previous module): `jax.lax.optimization_barrier` does
not survive XLA's CPU pipeline, so the skinning loops recomputed their inputs' producers (the
template's add, the weights' transpose, the cotangent's transpose) inside the loop, 2x slower
(`smpl.lbs._materialise` now writes them out: an exact integer reduction, which neither
fuses into its consumer nor goes to YNNPACK, whose float sum with zero took 123 ms against 1
ms for the blend's [256, 3, 6890]); and the outer products were a stack of twelve slices, run
as twelve passes and a copy (25 ms; now one broadcast product, 6 ms).
"""

from __future__ import annotations

import argparse
import json
import os

# torch's OpenMP workers otherwise spin for a while after each call, stealing
# the cores from XLA's threads in the repetition that follows.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import smpl


def _time(fn, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _jax_cases(model, key):
    fwd = jax.jit(smpl.forward)
    jnt = jax.jit(smpl.joints)

    def loss(model, betas, pose):
        return jnp.sum(smpl.forward(model, betas, pose).vertices ** 2)

    grad = jax.jit(jax.value_and_grad(loss, argnums=(1, 2)))

    def inputs(b):
        k1, k2 = jax.random.split(jax.random.fold_in(key, b))
        return jax.random.normal(k1, (b, 10)), 0.3 * jax.random.normal(k2, (b, 24, 3))

    cases = {}
    for b in (1, 64, 256, 1024):
        betas, pose = inputs(b)
        cases[f"forward@{b}"] = (b, lambda betas=betas, pose=pose: fwd(model, betas, pose).vertices.block_until_ready())
    betas, pose = inputs(256)
    cases["fwd+bwd@256"] = (256, lambda betas=betas, pose=pose: jax.block_until_ready(grad(model, betas, pose)))
    for b in (256, 4096):
        betas, pose = inputs(b)
        cases[f"joints@{b}"] = (b, lambda betas=betas, pose=pose: jnt(model, betas, pose).block_until_ready())
    return cases


def _scan_joints_cases(model, key):
    """`smpl.joints` with the kinematic chain as the `lax.scan` over the joints it was before
    (`smpl.lbs.scan_chain`): the baseline of the joints-only rows."""
    from smpl import lbs

    @jax.jit
    def jnt(model, betas, pose):
        rot = jnp.transpose(smpl.pose_to_matrices(pose, model.num_joints), (2, 3, 1, 0))  # [3, 3, J, n]
        j_rest = jnp.transpose(smpl.rest_joints(model, betas), (2, 1, 0))  # [3, J, n]
        _, pos = lbs.scan_chain(model.parents, rot, j_rest)
        return jnp.transpose(pos, (2, 1, 0))

    cases = {}
    for b in (256, 4096):
        k1, k2 = jax.random.split(jax.random.fold_in(key, b))
        betas, pose = jax.random.normal(k1, (b, 10)), 0.3 * jax.random.normal(k2, (b, 24, 3))
        cases[f"joints@{b}"] = (b, lambda betas=betas, pose=pose: jnt(model, betas, pose).block_until_ready())
    return cases


def _smplx_cases(pkl_path: str, seed: int):
    try:
        import torch
        import smplx
    except Exception as e:  # noqa: BLE001 - optional comparison
        print(f"(smplx comparison skipped: {type(e).__name__}: {e})")
        return {}
    import warnings
    warnings.filterwarnings("ignore")
    torch.set_num_threads(os.cpu_count() or 1)
    g = torch.Generator().manual_seed(seed)
    cases = {}
    bodies = {}

    def body(b):
        if b not in bodies:
            bodies[b] = smplx.SMPL(model_path=pkl_path, batch_size=b, num_betas=10)
        return bodies[b]

    def inputs(b, grad=False):
        betas = torch.randn(b, 10, generator=g)
        go = 0.3 * torch.randn(b, 3, generator=g)
        bp = 0.3 * torch.randn(b, 69, generator=g)
        if grad:
            for t in (betas, go, bp):
                t.requires_grad_(True)
        return betas, go, bp

    for b in (1, 64, 256, 1024):
        m, (betas, go, bp) = body(b), inputs(b)

        def f(m=m, betas=betas, go=go, bp=bp):
            with torch.no_grad():
                m(betas=betas, global_orient=go, body_pose=bp)
        cases[f"forward@{b}"] = (b, f)
    m, (betas, go, bp) = body(256), inputs(256, grad=True)

    def fb():
        out = m(betas=betas, global_orient=go, body_pose=bp)
        (out.vertices ** 2).sum().backward()
    cases["fwd+bwd@256"] = (256, fb)
    return cases


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="random",
                   help="SMPL .pkl/.npz file, or 'random' for an SMPL-sized random model")
    p.add_argument("--reps", type=int, default=15, help="timed repetitions per case")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/bench_smpl", help="folder for results.json")
    args = p.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")

    tmp = tempfile.TemporaryDirectory()
    if args.model == "random":
        from smpl.testing import random_model
        model = random_model(seed=args.seed)
        src = "random SMPL-sized model (6890 vertices, 207 pose directions)"
    else:
        model = smpl.load(args.model)
        src = args.model
    pkl = str(smpl.save_pkl(model, Path(tmp.name) / "SMPL_NEUTRAL.pkl"))
    print(f"model: {src}: {model}")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs")

    ours = _jax_cases(model, jax.random.PRNGKey(args.seed))
    ref = _smplx_cases(pkl, args.seed)
    ref.update(_scan_joints_cases(model, jax.random.PRNGKey(args.seed)))
    # warm up (compile) everything first
    for cases in (ours, ref):
        for _, fn in cases.values():
            fn()
            fn()

    results = {}
    print(f"\n{'case':<14}{'patient-jax /s':>16}{'smplx /s':>12}{'ratio':>8}   (joints: against the lax.scan chain)")
    for name, (b, fn) in ours.items():
        t_ours, t_ref = [], []
        for _ in range(args.reps):  # alternate the two implementations
            t_ours += _time(fn, 1)
            if name in ref:
                t_ref += _time(ref[name][1], 1)
        r = {"batch": b, "ours_samples_per_s": b / statistics.median(t_ours)}
        line = f"{name:<14}{r['ours_samples_per_s']:>16,.0f}"
        if t_ref:
            peer = "scan_chain" if name.startswith("joints") else "smplx"
            r[f"{peer}_samples_per_s"] = b / statistics.median(t_ref)
            r["ratio"] = r["ours_samples_per_s"] / r[f"{peer}_samples_per_s"]
            line += f"{r[f'{peer}_samples_per_s']:>12,.0f}{r['ratio']:>8.2f}"
        print(line)
        results[name] = r
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"model": src, "results": results}, indent=2))
    print(f"\nwrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
