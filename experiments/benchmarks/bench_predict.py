"""`predict` end to end on the CPU, against the sum of the PyTorch networks, in one run.

    python experiments/benchmarks/bench_predict.py                       # torch in this Python
    python experiments/benchmarks/bench_predict.py --torch-python /path/to/venv/bin/python
    python experiments/benchmarks/bench_predict.py --cases shipped --skip-torch   # the shipped weights only

Cases (float32, full 512 x 424 SLP frames, medians over --reps after a warm-up call):
1. the shipped config (`load_pretrained()`: two HRNet-W18-small at 96 x 96, fusion, the
   small regressor, the open body model; two detector passes), batch 1 and 8;
2. the paper's config: two HRNet-W32 at 256 x 256, the attentive fusion, a ResNet-18
   regressor and SMPL (the open body model), one detector pass, random weights; batch 1 and 8.
   Also with two passes, as the shipped config runs.
Both include everything `predict` does: finding the patient, the crops, decoding, the
regressor's heatmaps, SMPL and the placement.

PyTorch: timm `hrnet_w32` (stem + four stages) twice (two models) at 256 x 256 plus timm
`resnet18(in_chans=14)` at 64 x 64, channels_last, `no_grad`, as many threads as cores: only the
networks, no pre- or post-processing. They run in this process, alternating with ours repetition
by repetition (`bench_models.alternate`), so that the machine's drift over minutes falls on both
alike. (`--torch-python` runs them in a subprocess of another Python instead, before and after
ours, and takes the mean of the two: on this machine, whose speed moves by up to 30% within
minutes, that measured the batch-1 ratio at 0.86-0.99x where the alternating runs gave
0.63-0.77x.) The ratio printed is our `predict` time / that sum (<= 1.0: predict is no slower
than the PyTorch networks alone).
Results go to --out/results.json.

`--profile` also times the paper config's steps one at a time
(`patient_jax.infer.pipeline.predict_stages`). Where the time goes (2 cores, 2026-12-22, paper
config, batch 8, 2,575 ms for the steps' sum, `predict` as one computation 2.6-2.7 s when
measured in the same process): the RGB detector 1,247 ms (48%), the depth detector 1,156 ms
(45%), the finder 46 ms, the regressor (its input heatmaps and the ResNet-18) 46 ms, the crops
30 ms, the fusion 25 ms, the decoding 19 ms, SMPL 6 ms, the placement 1 ms. At batch 1: 420 ms,
the detectors 197 + 187 ms (92%). So `predict` is its two HRNet-W32 passes: its ratio to the
PyTorch networks follows the HRNet ratio (`bench_models.py`), with 5-8% for everything else.

`--cases serving`: `predict-all` (`patient_jax.serve.run_dataset`, the shipped weights, batch 8)
over 64 frames written as PNG pairs to a folder, end to end from the files (reading on its
thread, the records written and fsynced), against `predict` in a loop over the same frames
already in memory (8 calls of 8), in the same run, both after their compile; the data
overhead is `predict-all / loop - 1` (the serving issue's floor: at most 15%).
"""

from __future__ import annotations

import argparse
import json
import os

# torch's OpenMP workers otherwise spin after each call, stealing the cores from XLA's threads
# in the repetition that follows (the two alternate).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import statistics
import subprocess
import sys
import time
from pathlib import Path


def median_time(fn, reps: int) -> float:
    fn()  # warm-up (compile)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def torch_peers() -> tuple[dict, dict]:
    """The PyTorch networks: (versions, {f"sum_b{b}": a callable that runs the three once})."""
    import timm
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    cl = torch.channels_last
    hr = [timm.create_model("hrnet_w32", pretrained=False).eval().to(memory_format=cl) for _ in range(2)]
    rn = timm.create_model("resnet18", pretrained=False, in_chans=14, num_classes=0).eval().to(memory_format=cl)

    def backbone(m, x):
        x = m.act1(m.bn1(m.conv1(x)))
        x = m.act2(m.bn2(m.conv2(x)))
        return m.stages(x)

    def peer(b):
        x = torch.rand(b, 3, 256, 256).to(memory_format=cl)
        h = torch.rand(b, 14, 64, 64).to(memory_format=cl)

        def run():
            with torch.no_grad():
                backbone(hr[0], x), backbone(hr[1], x), rn(h)
        return run

    info = {"torch": torch.__version__, "timm": timm.__version__, "threads": torch.get_num_threads()}
    return info, {f"sum_b{b}": peer(b) for b in (1, 8)}


def torch_sum(reps: int) -> dict:
    """The peers timed alone (`--torch-python`'s subprocess): medians over `reps`."""
    info, peers = torch_peers()
    return {**info, **{k: median_time(fn, reps) for k, fn in peers.items()}}


def frames(batch: int):
    import numpy as np

    # a rendered-looking frame is not needed for timing: a bed plane with a raised body
    y, x = np.mgrid[:512, :424].astype(np.float32)
    d = np.full((512, 424), 2.85, np.float32)
    bed = (x >= 120) & (x <= 300) & (y >= 60) & (y <= 460)
    d[bed] = 2.1
    d[(x >= 180) & (x <= 240) & (y >= 100) & (y <= 400)] -= 0.15
    rgb = np.random.default_rng(0).random((512, 424, 3)).astype(np.float32)
    f = np.concatenate([rgb, d[..., None]], -1)
    return np.repeat(f[None], batch, 0)


CASES = ("shipped", "paper", "paper_2pass", "serving")


def serving_case(reps: int) -> dict:
    """predict-all from files against predict in a loop in memory (module docstring)."""
    import tempfile

    import cv2
    import jax
    import numpy as np

    from data_synth.slp_layout import DEPTH_K
    from patient_jax import infer as I
    from patient_jax.serve.batch import run_dataset
    from patient_jax.serve.sources import FolderSource

    params = I.load_pretrained()
    rng = np.random.default_rng(1)
    base = frames(1)[0]
    xs = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        np.savetxt(tmp / "intrinsics.txt", DEPTH_K)
        for i in range(64):
            f = base.copy()
            f[..., 3] = np.roll(f[..., 3], int(rng.integers(-30, 30)), axis=0)
            rgb = np.round(f[..., :3] * 255).astype(np.uint8)
            depth = np.round(f[..., 3] * 1000).astype(np.uint16)
            cv2.imwrite(str(tmp / "rgb" / f"{i:03d}.png"), rgb[..., ::-1])
            cv2.imwrite(str(tmp / "depth" / f"{i:03d}.png"), depth)
            xs.append(np.concatenate([rgb.astype(np.float32) / 255, depth[..., None].astype(np.float32) / 1000], -1))
        x = np.stack(xs)
        src = FolderSource(tmp)
        run_dataset(src, params, tmp / "warm", batch=8, progress=False)  # the compiles: predict-all's ...
        jax.block_until_ready(I.predict(params, x[:8], DEPTH_K))  # ... and predict's (another jitted function)
        loop, full = [], []
        for r in range(max(3, reps // 3)):
            t0 = time.perf_counter()
            for b in range(8):
                jax.block_until_ready(I.predict(params, x[8 * b:8 * b + 8], DEPTH_K))
            loop.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_dataset(src, params, tmp / f"run{r}", batch=8, progress=False)
            full.append(time.perf_counter() - t0)
    t_loop, t_all = statistics.median(loop), statistics.median(full)
    print(f"[jax] predict-all over 64 frames from files: {t_all:.2f} s ({64 / t_all:.2f} frames/s); predict in a "
          f"loop in memory: {t_loop:.2f} s ({64 / t_loop:.2f} frames/s); data overhead {100 * (t_all / t_loop - 1):+.1f}% "
          f"(floor: <= 15%)", flush=True)
    return {"serving_predict_all_s": t_all, "serving_loop_s": t_loop, "serving_overhead": t_all / t_loop - 1,
            "serving_frames": 64}


def stage_profile(params, batch: int, reps: int) -> dict:
    """`predict`'s steps timed one at a time (`patient_jax.infer.pipeline.predict_stages`), each
    after its compile, medians over `reps`: stage name -> seconds for the batch."""
    import jax
    import jax.numpy as jnp

    from patient_jax.infer.pipeline import predict_stages
    from data_synth.slp_layout import DEPTH_K

    st = {"rgbd": jnp.asarray(frames(batch)), "K": jnp.broadcast_to(jnp.asarray(DEPTH_K, jnp.float32), (batch, 3, 3))}
    out = {}
    for name, fn in predict_stages(params):
        new = jax.block_until_ready(fn(st))
        out[name] = median_time(lambda fn=fn: jax.block_until_ready(fn(st)), reps)
        st.update(new)
    return out


def jax_cases(which=CASES) -> tuple[dict, dict, dict]:
    """Our cases after their compile: ({f"{name}_b{b}": a callable that runs predict once},
    {the same keys + "_compile_s": the first call's seconds}, {name: its params})."""
    import jax

    from patient_jax import infer as I

    shipped = I.load_pretrained() if I.PRETRAINED["synthetic-small"].is_file() else None
    cases = []
    if shipped is not None:
        cases.append(("shipped", shipped))
    paper = I.PredictConfig(input_size=256, rgb_arch="w32", depth_arch="w32", head="linear",
                            regressor_arch="resnet18", passes=1)
    p1 = I.init_params(jax.random.PRNGKey(0), paper)
    cases.append(("paper", p1))
    cases.append(("paper_2pass", I.PredictParams(rgb=p1.rgb, depth=p1.depth, fusion=p1.fusion, regressor=p1.regressor,
                                                 body=p1.body, config=I.PredictConfig(
                                                     **{**paper.__dict__, "passes": 2}))))
    fns, info, params = {}, {}, {}
    for name, prm in cases:
        if name not in which:
            continue
        params[name] = prm
        for b in (1, 8):
            x = frames(b)
            fn = (lambda prm=prm, x=x: jax.block_until_ready(I.predict(prm, x)))
            t0 = time.perf_counter()
            fn()
            info[f"{name}_b{b}_compile_s"] = time.perf_counter() - t0
            fns[f"{name}_b{b}"] = fn
    return fns, info, params


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--torch-python", default=None,
                   help="time the peers in a subprocess of this Python (with torch and timm), before and after "
                        "ours, instead of alternating with ours in this process")
    p.add_argument("--skip-torch", action="store_true")
    p.add_argument("--torch-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    p.add_argument("--profile", action="store_true",
                   help="also time the paper config's steps one at a time (predict_stages)")
    p.add_argument("--out", default="out/bench_predict")
    args = p.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")
    which = tuple(c for c in args.cases.split(",") if c)
    bad = [c for c in which if c not in CASES]
    if bad or not which:
        p.error(f"--cases: unknown {bad or args.cases!r}; choose from {', '.join(CASES)}")
    if args.torch_only:
        print(json.dumps(torch_sum(args.reps)))
        return 0
    import jax

    from bench_models import alternate  # the benchmarks' own set-ups (this script's folder is on sys.path)

    res: dict = {"jax": jax.__version__, "cores": os.cpu_count(), "reps": args.reps}
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores", flush=True)

    def torch_run(when: str):
        r = subprocess.run([args.torch_python, __file__, "--torch-only", "--reps", str(args.reps)],
                           capture_output=True, text=True)
        if r.returncode:
            print(f"PyTorch reference skipped ({args.torch_python}: {r.stderr.strip().splitlines()[-1:]})", flush=True)
            return None
        t = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"[torch {t['torch']}, timm {t['timm']}, {t['threads']} threads, {when}] 2 x hrnet_w32 + resnet18: "
              f"batch 1 {t['sum_b1'] * 1e3:.1f} ms, batch 8 {t['sum_b8'] * 1e3:.1f} ms", flush=True)
        return t

    # the peers: in this process (alternating with ours), or in another Python's subprocess
    peers, t, before = {}, None, None
    if not args.skip_torch and args.torch_python is None:
        try:
            info, peers = torch_peers()
        except ImportError as e:
            print(f"PyTorch reference skipped ({e}); install torch and timm, or pass --torch-python", flush=True)
    elif not args.skip_torch:
        before = torch_run("before ours")
    if "serving" in which:
        res.update(serving_case(args.reps))
    fns, compile_s, params = jax_cases(which)
    # each of our cases alternates with the peer of its batch size (timed again for each case)
    peer_of = {k: peers[f"sum_b{k.rsplit('_b', 1)[1]}"] for k in fns} if peers else {}
    ours_t, peer_t = alternate(fns, peer_of, args.reps)
    res["jax_predict"] = ours = {**ours_t, **compile_s}
    for k, v in ours_t.items():
        b = int(k.rsplit("_b", 1)[1])
        print(f"[jax] predict {k.rsplit('_b', 1)[0]} batch {b}: {v * 1e3:.1f} ms ({v * 1e3 / b:.1f} ms a frame; first "
              f"call {compile_s[k + '_compile_s']:.1f} s)", flush=True)
    if peers:
        t = {**info, "alternating": True, "per_case": peer_t,
             # the paper config's alternating peer times are the reference of each batch size
             **{f"sum_b{b}": peer_t[f"paper_b{b}"] for b in (1, 8) if f"paper_b{b}" in peer_t}}
        for b in (1, 8):
            if f"sum_b{b}" not in t:
                alt = [v for k, v in peer_t.items() if k.endswith(f"_b{b}")]
                if alt:
                    t[f"sum_b{b}"] = statistics.median(alt)
        print(f"[torch {t['torch']}, timm {t['timm']}, {t['threads']} threads, alternating with ours] "
              f"2 x hrnet_w32 + resnet18: " + ", ".join(f"batch {b} {t[f'sum_b{b}'] * 1e3:.1f} ms"
                                                         for b in (1, 8) if f"sum_b{b}" in t), flush=True)
        res["pytorch"] = t
    elif before is not None:
        after = torch_run("after ours")
        if after is not None:
            t = {**before, **{k: (before[k] + after[k]) / 2 for k in before if k.startswith("sum_")}}
            t["before"], t["after"], t["alternating"] = before, after, False
            res["pytorch"] = t
    if args.profile and "paper" in params:
        for b in (1, 8):
            stages = stage_profile(params["paper"], b, args.reps)
            ours[f"paper_b{b}_stages"] = stages
            total = sum(stages.values())
            print(f"    the paper config's steps one at a time (predict_stages), batch {b}:", flush=True)
            for k, v in stages.items():
                print(f"      {k:16s} {v * 1e3:8.1f} ms  {100 * v / total:5.1f}%", flush=True)
            print(f"      {'sum':16s} {total * 1e3:8.1f} ms  (predict, one computation: "
                  f"{ours['paper_b' + str(b)] * 1e3:.1f} ms)", flush=True)
    if t is not None:
        res["ratios"] = {}
        print(f"{'case':40s} {'predict ms':>10s} {'torch ms':>9s} {'ratio':>6s}")
        for name in ("paper", "paper_2pass", "shipped"):
            for b in (1, 8):
                k = f"{name}_b{b}"
                ref = peer_t.get(k) if peers else t.get(f"sum_b{b}")
                if k in ours and ref:
                    ratio = ours[k] / ref
                    res["ratios"][k] = ratio
                    print(f"{name + ' config, batch ' + str(b):40s} {ours[k] * 1e3:10.1f} {ref * 1e3:9.1f} {ratio:6.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
