"""Network speed on the CPU against the PyTorch references, in one run.

    python experiments/benchmarks/bench_models.py            # all cases
    python experiments/benchmarks/bench_models.py --reps 5 --skip-torch

Cases (float32, medians over --reps after a warm-up call):
1. HRNet-W32 forward, 256 x 256 RGB, batch 1 and 8 (inference: running batch norm).
   PyTorch: timm `hrnet_w32` (stem + the four stages, i.e. the backbone without the
   classification head; its stage 4 fuses into all four branches, ours into the
   highest-resolution one and adds the 1x1 heatmap head), channels_last, no grad.
2. Mesh-regressor train step, batch 64, 64 x 64 x 14 heatmaps: ResNet-18 (14 input
   channels) + 3-step IEF head (2 x 1024) -> 157 parameters, MSE loss, Adam.
   PyTorch: timm `resnet18(in_chans=14)`, channels_last, with the same IEF head and Adam.

Each JAX case runs twice: jitted with `patient_jax.xla.jit` (the project's CPU
compiler options) and with plain `jax.jit` (XLA's defaults), to show what the options
buy. The ratio printed is JAX time / PyTorch time (<= 1.0: JAX no slower).
PyTorch uses as many intra-op threads as XLA (the machine's cores). The two alternate
repetition by repetition (after a warm-up call each), so that the machine's drift over
minutes falls on both alike.
Results go to --out/results.json.
"""

from __future__ import annotations

import argparse
import json
import os

# torch's OpenMP workers otherwise spin after each call, stealing the cores from XLA's threads
# in the repetition that follows (the two alternate).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from patient_jax import models as M
from patient_jax.xla import jit as pj_jit


def hrnet_forward(batch: int):
    """HRNet-W32's forward at `batch`: `(f, variables, images)`, `f(variables, images)` not jitted."""
    m = M.HRNetW32(num_joints=14)
    x = jax.random.uniform(jax.random.key(0), (batch, 256, 256, 3))
    v = m.init(jax.random.key(1), x[:1])
    return (lambda v, x: m.apply(v, x)[0]), v, x


def jax_hrnet(batch: int, jit):
    """HRNet-W32's forward at `batch`: a callable that runs it once."""
    fn, v, x = hrnet_forward(batch)
    f = jit(fn)
    return lambda: jax.block_until_ready(f(v, x))


def regressor_train_step(batch: int = 64):
    """The mesh regressor's train step: `(train_step, state)`, `train_step(state, key) -> (state,
    loss)` not jitted."""
    reg = M.MeshRegressor()
    x = jax.random.uniform(jax.random.key(0), (batch, 64, 64, 14))
    v = reg.init({"params": jax.random.key(1), "dropout": jax.random.key(2)}, x[:2])
    target = jax.random.normal(jax.random.key(3), (batch, 157))
    tx = optax.adam(1e-4)

    def loss_fn(params, stats, key):
        (out, aux), upd = reg.apply({"params": params, "batch_stats": stats}, x, train=True,
                                    rngs={"dropout": key}, mutable=["batch_stats"])
        loss = 0.0
        for it in aux["iterations"]:
            theta = jnp.concatenate([it["rot6d"].reshape(batch, -1), it["betas"], it["cam"]], -1)
            loss = loss + jnp.mean((theta - target) ** 2)
        return loss, upd["batch_stats"]

    def train_step(state, key):
        params, stats, opt = state
        (loss, stats), g = jax.value_and_grad(loss_fn, has_aux=True)(params, stats, key)
        u, opt = tx.update(g, opt, params)
        return (optax.apply_updates(params, u), stats, opt), loss

    return train_step, (v["params"], v["batch_stats"], tx.init(v["params"]))


def jax_regressor_step(jit, batch: int = 64):
    """The mesh regressor's train step: a callable that runs one step."""
    train_step, state = regressor_train_step(batch)
    step = jit(train_step, donate_argnums=0)
    state = [state]
    i = [0]

    def run():
        i[0] += 1
        state[0], loss = step(state[0], jax.random.key(i[0]))
        jax.block_until_ready(loss)

    return run


def torch_cases() -> tuple[dict, dict]:
    """timm's networks: (versions, {case: a callable that runs it once})."""
    import timm
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    info = {"torch": torch.__version__, "timm": timm.__version__, "threads": torch.get_num_threads()}
    out = {}
    cl = torch.channels_last
    hr = timm.create_model("hrnet_w32", pretrained=False).eval().to(memory_format=cl)

    def backbone(x):
        x = hr.act1(hr.bn1(hr.conv1(x)))
        x = hr.act2(hr.bn2(hr.conv2(x)))
        return hr.stages(x)

    def no_grad(fn):
        def run():
            with torch.no_grad():
                fn()
        return run

    for b in (1, 8):
        x = torch.rand(b, 3, 256, 256).to(memory_format=cl)
        out[f"hrnet_w32_b{b}"] = no_grad(lambda x=x: backbone(x))

    class IEF(torch.nn.Module):
        def __init__(self, feat=512, n=157, hidden=1024):
            super().__init__()
            self.fc1 = torch.nn.Linear(feat + n, hidden)
            self.fc2 = torch.nn.Linear(hidden, hidden)
            self.dec = torch.nn.Linear(hidden, n)
            self.drop = torch.nn.Dropout(0.5)

        def forward(self, f):
            theta = torch.zeros(f.shape[0], 157)
            outs = []
            for _ in range(3):
                h = self.drop(torch.relu(self.fc1(torch.cat([f, theta], 1))))
                h = self.drop(torch.relu(self.fc2(h)))
                theta = theta + self.dec(h)
                outs.append(theta)
            return outs

    trunk = timm.create_model("resnet18", pretrained=False, in_chans=14, num_classes=0).to(memory_format=cl)
    head = IEF()
    params = list(trunk.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, 1e-4)
    x = torch.rand(64, 14, 64, 64).to(memory_format=cl)
    target = torch.randn(64, 157)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = sum(((t - target) ** 2).mean() for t in head(trunk(x)))
        loss.backward()
        opt.step()

    trunk.train()
    head.train()
    out["regressor_step_b64"] = step
    return info, out


def alternate(ours: dict, peer: dict, reps: int) -> tuple[dict, dict]:
    """Median seconds of every case, ours and the peer's repetitions alternating (a warm-up
    call each first), so that the machine's drift over minutes falls on both alike."""
    for fn in list(ours.values()) + list(peer.values()):
        fn()
    t_ours, t_peer = {k: [] for k in ours}, {k: [] for k in peer}
    for _ in range(reps):
        for k in ours:
            for fn, ts in ((ours[k], t_ours[k]), (peer.get(k), t_peer.get(k))):
                if fn is None:
                    continue
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
    med = lambda d: {k: statistics.median(v) for k, v in d.items() if v}  # noqa: E731
    return med(t_ours), med(t_peer)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--skip-torch", action="store_true")
    p.add_argument("--skip-default-jit", action="store_true", help="skip the plain jax.jit runs")
    p.add_argument("--out", default="out/bench_models")
    args = p.parse_args(argv)
    from patient_jax.xla import tune_host_allocator
    print(f"host allocator tuned (patient_jax.xla.tune_host_allocator): {tune_host_allocator()}")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores")
    res: dict = {"jax": jax.__version__, "cores": os.cpu_count(), "reps": args.reps}
    jits = {"patient_jax.xla.jit": pj_jit} if args.skip_default_jit else {"patient_jax.xla.jit": pj_jit,
                                                                            "jax.jit": jax.jit}
    peer, info = {}, None
    if not args.skip_torch:
        try:
            info, peer = torch_cases()
        except ImportError as e:
            print(f"PyTorch reference skipped ({e}); install torch and timm to compare")
    for name, jit in jits.items():
        cases = {f"hrnet_w32_b{b}": jax_hrnet(b, jit) for b in (1, 8)}
        cases["regressor_step_b64"] = jax_regressor_step(jit)
        # the project's jit alternates with the peer; plain jax.jit (for what the options buy) alone
        r, t = alternate(cases, peer if name == "patient_jax.xla.jit" else {}, args.reps)
        for b in (1, 8):
            print(f"[{name}] HRNet-W32 forward 256x256 batch {b}: {r[f'hrnet_w32_b{b}'] * 1e3:.1f} ms", flush=True)
        print(f"[{name}] mesh-regressor train step batch 64: {r['regressor_step_b64'] * 1e3:.1f} ms", flush=True)
        res[name] = r
        if t:
            res["pytorch"] = {**info, **t}
    if "pytorch" in res:
        t = res["pytorch"]
        print(f"torch {t['torch']}, timm {t['timm']}, {t['threads']} threads (repetitions alternating with ours)")
        ours = res["patient_jax.xla.jit"]
        print(f"{'case':34s} {'ours ms':>9s} {'torch ms':>9s} {'ratio':>6s}")
        res["ratios"] = {}
        for k, label in (("hrnet_w32_b1", "HRNet-W32 fwd 256^2, batch 1"), ("hrnet_w32_b8", "HRNet-W32 fwd 256^2, batch 8"),
                         ("regressor_step_b64", "regressor train step, batch 64")):
            ratio = ours[k] / t[k]
            res["ratios"][k] = ratio
            print(f"{label:34s} {ours[k] * 1e3:9.1f} {t[k] * 1e3:9.1f} {ratio:6.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
