"""The roofline of the network floors: what the arithmetic alone allows, against the peer.

    python experiments/benchmarks/bench_roofline.py [--cases hrnet_b1,...] [--kernels]

For each computation behind a performance floor (HRNet-W32 at batch 1 and 8, the regressor's
train step at batch 64, `predict` at the paper config at batch 1 and 8, SMPL's forward and
forward + backward at batch 256), `patient_jax.xla.matmul_ops` counts the FLOPs of its matrix
products and convolutions (XLA's cost analysis, 2 per multiply-add, padding zeros not counted).
Then, alternating repetition by repetition so that the machine's drift falls on all alike:
ours (jitted with `patient_jax.xla.jit`), the PyTorch peer of the floor (as bench_models and
bench_predict run it), and a 2048^3 float32 matrix product in XLA and in torch: the faster of
the two is the machine's matmul peak. Printed per case:

- `at peak`: our FLOPs / the peak, the time if every product and convolution ran at the best
  rate this machine reaches on a large product and nothing else took any time;
- its ratio to the peer's time: the best ratio any implementation of our network can reach.
  A floor below it is beyond the roofline;
- the same at XLA's own peak (its 2048^3 product, Eigen's GEMM, which on the 2-core machine
  runs at about 3/4 of torch's): the best ratio with XLA's CPU kernels, whose convolutions
  run at up to that rate and not above it (`--kernels` shows them);
- the share of the peak that ours and the peer reach (the peer's FLOPs by
  `torch.utils.flop_counter`, which counts the padding zeros too);
- with `--kernels`, every distinct product and convolution timed alone (`time_matmul_ops`),
  the largest of them, and their sum.

Results go to --out/results.json; `run_all.py` shows the best ratio beside each floor.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from patient_jax import xla

CASES = ("hrnet_b1", "hrnet_b8", "regressor_b64", "predict_b1", "predict_b8", "smpl_forward_b256",
         "smpl_fwd_bwd_b256")


def _ours(case: str):
    """`(fn, args)` for a case: what the benchmark behind its floor times."""
    import bench_models  # the benchmarks' own set-ups (this script's folder is on sys.path)

    if case.startswith("hrnet_b"):
        fn, v, x = bench_models.hrnet_forward(int(case[len("hrnet_b"):]))
        return fn, (v, x)
    if case == "regressor_b64":
        step, state = bench_models.regressor_train_step(64)
        return step, (state, jax.random.key(0))
    if case.startswith("predict_b"):
        import bench_predict
        from data_synth.slp_layout import DEPTH_K
        from patient_jax import infer as I
        from patient_jax.infer.pipeline import predict_core

        b = int(case[len("predict_b"):])
        cfg = I.PredictConfig(input_size=256, rgb_arch="w32", depth_arch="w32", head="linear",
                              regressor_arch="resnet18", passes=1)
        params = I.init_params(jax.random.PRNGKey(0), cfg)
        K = jnp.broadcast_to(jnp.asarray(DEPTH_K, jnp.float32), (b, 3, 3))
        return (lambda x, K: predict_core(params, x, K)), (jnp.asarray(bench_predict.frames(b)), K)
    if case.startswith("smpl_"):
        import smpl
        from smpl.testing import random_model

        model = random_model(0)
        k1, k2 = jax.random.split(jax.random.PRNGKey(0))
        betas, pose = jax.random.normal(k1, (256, 10)), 0.3 * jax.random.normal(k2, (256, 24, 3))
        if case == "smpl_forward_b256":
            return (lambda b, p: smpl.forward(model, b, p).vertices), (betas, pose)
        loss = lambda b, p: jnp.sum(smpl.forward(model, b, p).vertices ** 2)  # noqa: E731
        return jax.value_and_grad(loss, argnums=(0, 1)), (betas, pose)
    raise ValueError(f"unknown case {case!r}; choose from {', '.join(CASES)}")


def _peer(case: str):
    """The PyTorch peer of a case, `(run, flops)`: a callable that runs it once and its FLOPs
    (`torch.utils.flop_counter`); None without torch/timm, or for SMPL (smplx's products are
    not what bounds it)."""
    if case.startswith("smpl_"):
        return None
    import importlib.util

    if importlib.util.find_spec("torch") is None or importlib.util.find_spec("timm") is None:
        return None
    import bench_models

    if case.startswith("predict_b"):  # bench_predict's peer: the two detectors and the regressor
        import bench_predict

        run = bench_predict.torch_peers()[1][f"sum_b{case[len('predict_b'):]}"]
    else:
        _, peer = bench_models.torch_cases()
        run = peer["regressor_step_b64" if case == "regressor_b64" else f"hrnet_w32_b{case[len('hrnet_b'):]}"]
    from torch.utils.flop_counter import FlopCounterMode

    run()
    with FlopCounterMode(display=False) as fc:
        run()
    return run, float(fc.get_total_flops())


def _peak_runs(n: int = 2048) -> dict:
    """`{name: (run, flops)}`: an n^3 float32 product in XLA (`patient_jax.xla.jit`) and, when it
    imports, in torch: the machine's matmul peak is the faster of the two."""
    import numpy as np

    a = jax.random.uniform(jax.random.PRNGKey(0), (n, n), np.float32)
    f = xla.jit(lambda a, b: a @ b)
    out = {"xla": (lambda: jax.block_until_ready(f(a, a)), 2.0 * n ** 3)}
    try:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
        t = torch.rand(n, n)
        out["torch"] = (lambda: torch.mm(t, t), 2.0 * n ** 3)
    except ImportError:
        pass
    return out


def run_case(case: str, reps: int, kernels: bool) -> dict:
    fn, args = _ours(case)
    ops = xla.matmul_ops(fn, *args)
    flops = sum(o.flops * o.count for o in ops)
    f = xla.jit(fn)
    peer = _peer(case)
    runs = {"ours": lambda: jax.block_until_ready(f(*args))}
    if peer is not None:
        runs["peer"] = peer[0]
    peaks = _peak_runs()
    runs.update({f"peak_{k}": r for k, (r, _) in peaks.items()})
    import bench_models

    t = bench_models.alternate(runs, {}, reps)[0]  # all of them alternating, repetition by repetition
    peak = max(fl / t[f"peak_{k}"] for k, (_, fl) in peaks.items())
    res = dict(flops=flops, peak_flops=peak, peaks={k: fl / t[f"peak_{k}"] for k, (_, fl) in peaks.items()},
               ours_s=t["ours"], at_peak_s=flops / peak, ours_efficiency=flops / t["ours"] / peak,
               distinct_ops=len(ops), executions=sum(o.count for o in ops))
    line = (f"{case:18s} {flops / 1e9:7.2f} GFLOP; peak {peak / 1e9:6.1f} GFLOP/s; ours {1e3 * t['ours']:7.1f} ms "
            f"({100 * res['ours_efficiency']:4.1f}% of peak)")
    if peer is not None:
        res.update(peer_s=t["peer"], peer_flops=peer[1], peer_efficiency=peer[1] / t["peer"] / peak,
                   best_ratio=res["at_peak_s"] / t["peer"])
        line += (f"; peer {1e3 * t['peer']:7.1f} ms, {peer[1] / 1e9:.2f} GFLOP ({100 * res['peer_efficiency']:4.1f}% "
                 f"of peak); at peak ours {1e3 * res['at_peak_s']:7.1f} ms = {res['best_ratio']:.2f}x the peer")
        if "xla" in res["peaks"]:
            res["xla_best_ratio"] = flops / res["peaks"]["xla"] / t["peer"]
            line += f"; at XLA's own peak ({res['peaks']['xla'] / 1e9:.0f} GFLOP/s) {res['xla_best_ratio']:.2f}x"
    print(line, flush=True)
    if kernels:
        times = xla.time_matmul_ops(ops)
        top = sorted(zip(ops, times), key=lambda ot: -ot[1] * ot[0].count)
        res["kernels_s"] = sum(tt * o.count for o, tt in zip(ops, times))
        res["ops"] = [dict(primitive=o.primitive, shapes=[list(a.shape) for a in o.avals], count=o.count,
                           flops=o.flops, seconds=tt, gflops=o.flops / tt / 1e9) for o, tt in top]
        print(f"    products alone: {1e3 * res['kernels_s']:.1f} ms over {len(ops)} distinct ops; the largest:")
        for o, tt in top[:4]:
            print(f"    {o.primitive:22s} {str([list(a.shape) for a in o.avals]):44s} x{o.count:<3d} "
                  f"{1e3 * tt * o.count:7.1f} ms  {o.flops / tt / 1e9:5.1f} GFLOP/s", flush=True)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--kernels", action="store_true", help="also time every distinct product alone")
    p.add_argument("--out", default="out/bench_roofline")
    args = p.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        p.error(f"--cases: unknown {bad}; choose from {', '.join(CASES)}")
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {xla.tune_host_allocator()}")
    print(f"jax {jax.__version__}, {os.cpu_count()} cores", flush=True)
    res = {"jax": jax.__version__, "cores": os.cpu_count(), "cases": {}}
    for c in cases:
        res["cases"][c] = run_case(c, args.reps, args.kernels)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
