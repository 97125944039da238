"""A tiny regression task (a 2-layer MLP with batch norm and dropout) for the training-loop
tests: compiles in a second, exercises params, batch stats, keys and data positions.

Run as a script it trains one run: `python tiny_task.py WORKDIR [key=value ...]`
(`nan_at=STEP` poisons that step's batch; `devices=N` uses the first N devices)."""

from __future__ import annotations

import dataclasses
import json
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from patient_jax import training
from patient_jax.train.config import TrainConfig, apply_overrides


@dataclasses.dataclass(frozen=True)
class TinyConfig(TrainConfig):
    steps: int = 12
    batch_size: int = 8
    checkpoint_every: int = 4
    width: int = 16
    nan_at: int = -1
    sleep_s: float = 0.0  # per batch (gives a test time to kill the run)
    epoch_size: int = 40
    lr: float = 0.01


class MLP(nn.Module):
    width: int

    @nn.compact
    def __call__(self, x, train=False):
        h = nn.Dense(self.width)(x)
        h = nn.BatchNorm(use_running_average=not train, momentum=0.9)(h)
        h = nn.Dropout(0.1, deterministic=not train)(nn.relu(h))
        return nn.Dense(1)(h)[:, 0]


class TinySource:
    """Example i of epoch e: x ~ N(0, 1)^4 from fold_in(seed, e, i), y = sum(x * w)."""

    def __init__(self, cfg: TinyConfig):
        self.cfg = cfg
        self.spe = cfg.epoch_size // cfg.batch_size

    def position(self, step):
        e, b = divmod(step, self.spe)
        return {"epoch": e, "example": b * self.cfg.batch_size}

    def batch(self, step, lo, hi):
        e, b = divmod(step, self.spe)
        idx = np.arange(b * self.cfg.batch_size, (b + 1) * self.cfg.batch_size)[lo:hi]
        rng = [np.random.default_rng([self.cfg.seed, e, int(i)]) for i in idx]
        x = np.stack([r.normal(size=4) for r in rng]).astype(np.float32)
        y = (x @ np.array([1.0, -2.0, 0.5, 3.0])).astype(np.float32)
        if self.cfg.sleep_s:
            import time
            time.sleep(self.cfg.sleep_s)
        if step == self.cfg.nan_at:
            x[0, 0] = np.nan
        return {"x": x, "y": y}


def make_task(cfg: TinyConfig) -> training.Task:
    model = MLP(cfg.width)

    def init(key, batch):
        return model.init({"params": key}, batch["x"])

    def loss(params, bs, batch, key):
        pred, upd = model.apply({"params": params, "batch_stats": bs}, batch["x"], train=True,
                                mutable=["batch_stats"], rngs={"dropout": key})
        mse = jnp.mean((pred - batch["y"]) ** 2)
        l1 = jnp.mean(jnp.abs(pred - batch["y"]))
        return mse + 0.1 * l1, {"mse": mse, "l1": l1}, upd["batch_stats"]

    def evaluate(v):
        x = np.random.default_rng(99).normal(size=(32, 4)).astype(np.float32)
        y = x @ np.array([1.0, -2.0, 0.5, 3.0])
        p = model.apply(v, x)
        return {"mse": float(np.mean((np.asarray(p) - y) ** 2))}

    return training.Task(init=init, loss=loss, data=TinySource(cfg), evaluate=evaluate, best_metric="mse",
                         describe="tiny")


def main(argv):
    workdir, sets = argv[0], argv[1:]
    devices = None
    rest = []
    for s in sets:
        if s.startswith("devices="):
            devices = int(s.split("=")[1])
        elif s.startswith("distributed="):
            addr, n, pid = s.split("=")[1].split(",")
            training.initialize_distributed(addr, int(n), int(pid))
        else:
            rest.append(s)
    cfg = apply_overrides(TinyConfig(), rest)
    mesh = training.make_mesh(jax.devices()[:devices] if devices else None)
    out = training.train(make_task(cfg), cfg, workdir, mesh=mesh, progress=False)
    if jax.process_index() == 0:
        flat = jax.tree_util.tree_flatten_with_path(jax.device_get(out["state"].params))[0]
        np.savez(f"{workdir}/final_params.npz", **{jax.tree_util.keystr(k): np.asarray(v) for k, v in flat})
    print(json.dumps({"steps": out["steps"], "start": out["start"]}))


if __name__ == "__main__":
    main(sys.argv[1:])
