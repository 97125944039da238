"""`refine` on the CPU at batch 8, with its hypotheses, against a pure-numpy nearest-point baseline.

    python experiments/benchmarks/bench_refine.py                 # --out out/bench_refine, --reps 3

The frames: 8 danaLab-like frames rendered here (`write_slp`, scene seed 77: 3 subjects x 3
covers, the first 8), the shipped weights' `predict` on them, then `refine` with the default
`RefineConfig` (the surface head, 4 hypotheses aligned rigidly, the full fit) on the batch of 8,
the compile excluded (a warm-up call first; medians over `--reps`). Also timed, to show where
the time goes: the same without hypotheses (`orientations=1, flips=False`), and with
`steps=0` (the samples, the surface head and the hypotheses' rigid alignment only).

The baseline, in the same run: the nearest-point search that `refine` does at every step,
written in numpy (the brute-force `[P, V']` squared distances and their argmin both ways, as
an ICP loop would), run as many times per frame as `refine` searches (`rigid_steps` x
hypotheses + `steps`), on the same sample and vertex counts. The ratio printed is refine's
time / the baseline's: below 1, the whole fit costs less than its correspondence search alone
written in numpy. Results go to `--out/results.json`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def median_time(fn, reps: int) -> float:
    jax.block_until_ready(fn())  # warm-up (compile)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def numpy_nearest(pts: np.ndarray, verts: np.ndarray, searches: int) -> float:
    """Seconds for `searches` brute-force nearest-point searches both ways (numpy)."""
    t0 = time.perf_counter()
    for _ in range(searches):
        d2 = (pts**2).sum(-1)[:, None] + (verts**2).sum(-1)[None, :] - 2.0 * pts @ verts.T
        d2.argmin(1)
        d2.argmin(0)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench_refine"))
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")

    import smpl
    from data_synth.slp import write_slp
    from patient_jax.data.frames import load_frames, stack_rows
    from patient_jax.geometry.table import table_from_extrinsics
    from patient_jax.infer.bundles import load_pretrained
    from patient_jax.infer.fitting import RefineConfig, refine
    from patient_jax.infer.pipeline import predict

    B = 8
    with tempfile.TemporaryDirectory() as tmp:
        write_slp(tmp, smpl.load("open"), [1, 2, 3], 1, seed=77, batch=1, progress=False)
        rows = load_frames(tmp, "danaLab")[:B]
    params = load_pretrained()
    rgbd, K = stack_rows(rows, "rgbd"), stack_rows(rows, "K")
    tables = [table_from_extrinsics(r["depth_R"], r["depth_t"]) for r in rows]
    pred = jax.block_until_ready(predict(params, rgbd, K))
    cfg = RefineConfig()
    cases = {"refine (default: surface head, 4 hypotheses, full fit)": cfg,
             "refine without hypotheses": dataclasses.replace(cfg, orientations=1, flips=False),
             "samples, surface head and hypotheses only (steps=0)": dataclasses.replace(cfg, steps=0)}
    res = {}
    for name, c in cases.items():
        t = median_time(lambda c=c: refine(params.body, pred, rgbd, K, c, tables)[0].vertices, a.reps)
        res[name] = t / B
        print(f"{name}: {1000 * t / B:.0f} ms a frame (batch {B})", flush=True)
    V = params.body.num_vertices
    verts = np.random.default_rng(0).normal(size=(len(range(0, V, cfg.vertex_stride)), 3)).astype(np.float32)
    pts = np.random.default_rng(1).normal(size=(cfg.points, 3)).astype(np.float32)
    searches = cfg.rigid_steps * cfg.hypotheses + cfg.steps
    base = statistics.median(numpy_nearest(pts, verts, searches) for _ in range(a.reps))
    main_name = next(iter(cases))
    ratio = res[main_name] / base
    print(f"numpy nearest-point baseline ({searches} searches of {cfg.points} x {verts.shape[0]}): "
          f"{1000 * base:.0f} ms a frame")
    print(f"ratio refine / numpy baseline: {ratio:.2f}x (refine {1000 * res[main_name]:.0f} ms a frame; floor: "
          f"<= 1000 ms a frame at batch 8)")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "results.json").write_text(json.dumps(
        {"batch": B, "seconds_per_frame": res, "numpy_baseline_s_per_frame": base, "ratio": ratio,
         "searches_per_frame": searches, "points": cfg.points, "fit_vertices": int(verts.shape[0]),
         "device": str(jax.devices()[0]), "date": time.strftime("%Y-%m-%d")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
