"""Synthetic training-pair throughput (data_synth), on the shipped open body model.

    python experiments/benchmarks/bench_synth.py            # + a full 330k-pair epoch
    python experiments/benchmarks/bench_synth.py --no-epoch

Prints pairs/s at batch 256 for targets and keypoints only (heatmaps off) and
with 64 x 64 x 14 heatmaps, each against a baseline measured in the same run:
the same jitted `sample_pair`, called per example in a Python loop (what
one gets without vmap). Then the wall time of one full epoch through
`PairStream` (330,000 pairs with heatmaps, batch 256). Figures are medians
over repetitions (after three warm-up calls: the compile, and the allocator reaching its
steady state); results go to --out as JSON.

Where the time goes (2 cores, 2026-12-22, batch 256): the pairs without heatmaps 3-4 ms (the
sampled poses, `smpl.joints_and_keypoints`, the cameras and crops), the heatmaps' augmentation
under a millisecond, drawing the [256, 64, 64, 14] float32 heatmaps (59 MB) 4-6 ms. That write
is the bound: with glibc's default allocator every call maps and page-faults a fresh 59 MB
block (37 ms for the write alone; `patient_jax.xla.tune_host_allocator`, which this script
calls, makes it 5 ms). The heatmaps are drawn in a computation of their own
(`data_synth.pairs`): fused with the augmentation, XLA recomputed the draws for every pixel.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
from tqdm import tqdm

import data_synth as ds
import smpl


def _median_rate(fn, n_items: int, reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):  # the compile, and the allocator's heap growing to its steady state
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return n_items / statistics.median(ts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="open")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--epoch-size", type=int, default=330_000)
    p.add_argument("--no-epoch", action="store_true", help="skip the full-epoch wall time")
    p.add_argument("--out", default="out/bench_synth")
    args = p.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")

    model = smpl.load(args.model)
    print(f"model: {args.model}: {model}; jax {jax.__version__}, {jax.devices()[0].platform}")
    results = {}
    for heatmaps in (False, True):
        cfg = ds.PairConfig(heatmaps=heatmaps)
        name = "with heatmaps" if heatmaps else "targets + keypoints"
        key = jax.random.PRNGKey(0)
        batched = lambda: jax.block_until_ready(ds.sample_pairs(key, model, cfg, args.batch))  # noqa: E731
        one = jax.jit(ds.sample_pair, static_argnums=2)
        keys = list(jax.random.split(key, 64))

        def loop():
            for k in keys:
                r = one(k, model, cfg)
            jax.block_until_ready(r)

        rate = _median_rate(batched, args.batch, args.reps)
        base = _median_rate(loop, len(keys), max(3, args.reps // 4))
        results[name] = dict(pairs_per_s=rate, baseline_loop_pairs_per_s=base, ratio=rate / base)
        print(f"{name:<22} batch {args.batch}: {rate:>10,.0f} pairs/s   per-example loop: {base:>8,.0f} pairs/s"
              f"   ratio {rate / base:,.1f}x")

    if not args.no_epoch:
        cfg = ds.PairConfig()
        stream = ds.PairStream(model, cfg, seed=0, epoch_size=args.epoch_size, batch_size=args.batch)
        jax.block_until_ready(stream.batch(0))
        t0 = time.perf_counter()
        for _ in tqdm(range(len(stream)), desc="one epoch"):
            b = next(stream)
        jax.block_until_ready(b)
        wall = time.perf_counter() - t0
        n = len(stream) * args.batch
        results["epoch"] = dict(pairs=n, wall_s=wall, pairs_per_s=n / wall)
        print(f"full epoch: {n:,} pairs with heatmaps in {wall:.1f} s ({n / wall:,.0f} pairs/s)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
