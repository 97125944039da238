"""RGB-D scene rendering throughput (data_synth.scene), on the shipped open body model.

    python experiments/benchmarks/bench_render.py [--batch 4] [--reps 5]

Renders SLP-like frames (depth 424 x 512 and RGB 576 x 1024 per frame, with a
blanket over the patient) in jitted batches, and, as the baseline in the
same run, trimesh ray casting of the same triangle geometry for the depth
image and for the RGB image of one frame (depth only, no shading, no
room: a lower bound on what a ray caster costs). Prints frames/s and the
ratio; results go to --out as JSON.

Where the time goes (2 cores, batch 4, the shipped open model, 2026-12-22; each stage jitted
alone and vmapped over the batch, so the stages do not add up to the whole exactly, and the
machine's noise is about 20%): the whole frame 240-250 ms (4 frames/s).
- RGB view, 576 x 1024: 107-186 ms. Its rasterizer takes 33-45 ms. The z-buffer's scatter-min
  alone, over the static budget of 220,000 blocks of 4 x 4 pixels (3.5 M candidates), takes
  11.8 ms at 3.4 ns a candidate. The four frames used 25,000-60,000 blocks; the budget is the
  worst case of the scene distribution, and every slot is computed. Ray casting the room takes
  17-25 ms; interpolating the normals 1.4-2 ms; the remaining per-pixel work is the rest.
- Shading: 30-43 ms (albedo and patterns, the lights, the 9-tap separable blur, noise, gamma).
- Depth view, 424 x 512: 42-73 ms, of which the rasterizer takes 14-23 ms (a budget of 110,000
  blocks of 3 x 3; 15,000-34,000 used). The sensor model takes 5-7 ms.
- Geometry (SMPL, pillow, cover) and vertex normals: 2-3 ms.
Measured and dropped: the view's and the shading's small products (`rays @ R`, the lights'
einsums) written out as multiply-adds made no difference (237 against 242 ms a frame, A/B in one
process). Materialising the rasterizer's outputs before their consumers made it slower (263 ->
304 ms). 20 frames/s is 50 ms a frame: about what the RGB rasterizer at its budget and the
shading take between them. The route there is a budget sized per frame (the blocks a frame
needs; this needs dynamic shapes, or a coarse-to-fine pass) and fewer passes over the pixels.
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
