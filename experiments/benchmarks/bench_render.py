"""RGB-D scene rendering throughput (data_synth.scene), on the shipped open body model.

    python experiments/benchmarks/bench_render.py [--batch 4] [--reps 5]

Renders SLP-like frames (depth 424 x 512 and RGB 576 x 1024 per frame, with a
blanket over the patient) in jitted batches, and, as the baseline in the
same run, trimesh ray casting of the same triangle geometry for the depth
image and for the RGB image of one frame (depth only, no shading, no
room: a lower bound on what a ray caster costs). Prints frames/s and the
ratio; results go to --out as JSON.

Where the time goes (2 cores, batch 4, the shipped open model, 2026-12-22; from a
`jax.profiler` trace of `render_scenes`, XLA's ops summed over both threads, so halve the
thread times for the wall clock; the machine's noise is about 20%):
- Before: 180-250 ms a frame. The largest op, a third of the RGB view, was the per-pixel normal
  (`where(body, interpolated, room)`, [H, W, 3]): XLA fused the room's ray casting into it and
  recomputed the casting for each of the three channels. The shading's pattern had the same
  problem, and the lights' einsums and the norms ran as YNNPACK dots and reductions over the
  pixels at a fraction of the multiply-adds' speed.
- Now: 100 ms a frame (10 frames/s; 1.8x, an A/B in one process against the previous module).
  `_room`'s per-pixel results and the two patterns are materialised once (`_materialise`; exact),
  the lights are written out (`_lighting`; exact), and the batched render is compiled without
  YNNPACK fusions (`_RENDER_CPU_OPTIONS`; the values move by float rounding, which flips 0.03% of
  the pixels' material at near-ties such as the cover's edge on the mattress).
- What is left is spread out: of 188 ms of thread time a frame, the largest ops are the 8-bit
  sRGB conversion (the gamma's power, 8.6 ms), the room's casting (RGB 15 ms, depth 10 ms), the
  rasterizers' block tests over their static budgets (RGB: 220,000 blocks of 4 x 4 pixels, of
  which a frame uses 25,000-60,000; 5 ms for the divisions alone), the z-buffers' scatter-min (RGB
  10 ms, 3.4 ns a candidate) and the winning faces' gathers. None is more than 5% of the frame.
- One frame at a time (`jax.jit(render_scene)`, XLA's default options): 186 -> 131 ms a frame
  (1.4x, A/B in one process, equal bits) once `materialise` became an integer reduction
  (`smpl.ops`): the float sum it was went to YNNPACK, which the batched render's options turn
  off but a plain `jax.jit` does not. A model closed over by that jit compiled in 24 s, 15 of
  them XLA's constant folding of two argmaxes over the skinning weights; they now run in numpy
  on a concrete model (9 s).
20 frames/s is 50 ms a frame: it needs every pass over the pixels halved, or a budget sized per
frame (the blocks a frame needs; dynamic shapes, or a coarse-to-fine pass).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth import render
from data_synth import scene as S


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out", default="out/bench_render")
    args = p.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")
    model = smpl.load("open")
    cfg = S.SceneConfig()
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    scenes = S.sample_scenes(keys, model, cfg)
    covers = jnp.arange(args.batch) % 3
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; batch {args.batch}")
    results = {}
    # batched
    jax.block_until_ready(S.render_scenes(jax.random.PRNGKey(1), model, scenes, covers, cfg))
    ts = []
    for r in range(args.reps):
        t0 = time.perf_counter()
        jax.block_until_ready(S.render_scenes(jax.random.PRNGKey(r), model, scenes, covers, cfg))
        ts.append(time.perf_counter() - t0)
    fps_batch = args.batch / statistics.median(ts)
    # one frame at a time (jitted)
    one = jax.jit(lambda k, s, c: S.render_scene(k, model, s, c, cfg))
    s0 = jax.tree_util.tree_map(lambda x: x[0], scenes)
    jax.block_until_ready(one(jax.random.PRNGKey(0), s0, 2))
    ts = []
    for r in range(args.reps):
        t0 = time.perf_counter()
        jax.block_until_ready(one(jax.random.PRNGKey(r), s0, 2))
        ts.append(time.perf_counter() - t0)
    fps_one = 1 / statistics.median(ts)
    # baseline: trimesh ray casting of the same geometry (depth and RGB cameras)
    try:
        import trimesh
        geo = S.scene_geometry(model, s0, jnp.int32(2), cfg)
        draw = np.asarray(geo["draw"])
        t0 = time.perf_counter()
        for K, R, t, (W, H) in ((cfg.depth_K, s0["depth_R"], s0["depth_t"], cfg.depth_size),
                                (cfg.rgb_K, s0["rgb_R"], s0["rgb_t"], cfg.rgb_size)):
            vc = np.asarray(geo["vertices"]) @ np.asarray(R).T + np.asarray(t)
            mesh = trimesh.Trimesh(vc, geo["faces"][draw], process=False)
            rays = np.asarray(render.pixel_rays(K, (H, W)), np.float64).reshape(-1, 3)
            mesh.ray.intersects_first(np.zeros_like(rays), rays)
        base = 1 / (time.perf_counter() - t0)
    except ImportError as e:
        print(f"trimesh ray casting unavailable ({e}); no baseline")
        base = float("nan")
    results = dict(batch=args.batch, frames_per_s_batched=fps_batch, frames_per_s_single=fps_one,
                   trimesh_frames_per_s=base, ratio_batched=fps_batch / base, ratio_single=fps_one / base)
    print(f"RGB-D frames (depth 424x512 + RGB 576x1024), batch {args.batch}: {fps_batch:6.1f} frames/s")
    print(f"RGB-D frames, one at a time (jitted):          {fps_one:6.1f} frames/s")
    print(f"trimesh ray casting of the same geometry:      {base:6.3f} frames/s   "
          f"ratio {fps_batch / base:,.0f}x (batched), {fps_one / base:,.0f}x (single)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
