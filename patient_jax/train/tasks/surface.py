"""The surface task: `models.SurfaceNet` learns what each depth sample over the patient sees.

    python experiments/train_surface.py --config cpu --workdir out/runs/surface \
        --set data_root=out/surface/train --set val_root=out/surface/val

The frames are `write_slp` roots (their `surface/` label maps: body, cover, other). Each
frame is run through `predict` with `weights` once, for its box and its mesh, as `refine`
sees them; `infer.surfaces.surface_inputs` samples the `grid x grid` inputs over the box,
with the table plane from the scene's truth (the calibration `refine` gets in the study)
and `grid_labels` the labels. Training: the cross-entropy over every sample (`class_weights`: the body's few samples count x3), each batch
flipped left-right and up-down at random, the table's height jittered by `table_jitter`
metres (a calibration's error). The evaluation, on `val_root` (danaLab validation
subjects only): the accuracy, each surface's recall, and the accuracy per cover. At the end
the last checkpoint is exported as `surface.npz` (`infer.surfaces.save_surface_head`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from data_synth.slp_layout import COVERS, SURFACES
from patient_jax import models as M
from patient_jax.data.frames import split_frames, stack_rows
from patient_jax.data.pipeline import ArraySource
from patient_jax.infer.batching import batched_apply, predict_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.surfaces import SurfaceHead, grid_labels, save_surface_head, surface_inputs, surface_probs
from patient_jax.train.config import TrainConfig
from patient_jax.train.loop import Task
from patient_jax.xla import jit

__all__ = ["SurfaceConfig", "get_config", "build_task", "grid_examples", "surface_scores", "DESCRIPTION"]

DESCRIPTION = "train_surface: what each depth sample sees (body, cover, other)"


@dataclasses.dataclass(frozen=True)
class SurfaceConfig(TrainConfig):
    data_root: str = "out/surface/train"
    val_root: str = "out/surface/val"
    lab: str = "danaLab"
    weights: str = "synthetic-small"  # predict's bundle: the boxes and meshes the head sees
    width: int = 16
    grid: int = 64
    eval_batch: int = 16
    table_jitter: float = 0.01  # metres
    class_weights: tuple = (1.0, 3.0, 1.0)  # other, body, cover: the body is ~6% of the samples

    def __post_init__(self):
        super().__post_init__()
        if self.grid < 4 or self.grid % 4 or self.width < 1:
            raise ValueError(f"SurfaceConfig: grid must be a multiple of 4 and width >= 1, got {self.grid}, "
                             f"{self.width}")
        if len(self.class_weights) != len(SURFACES) or not all(w > 0 for w in self.class_weights):
            raise ValueError(f"SurfaceConfig: class_weights must be {len(SURFACES)} positive numbers ({SURFACES}), "
                             f"got {self.class_weights}")
        if not self.table_jitter >= 0:
            raise ValueError(f"SurfaceConfig: table_jitter must be >= 0, got {self.table_jitter}")


def get_config(variant: str = "cpu") -> SurfaceConfig:
    if variant == "smoke":
        return SurfaceConfig(steps=8, batch_size=4, width=4, grid=16, lr=3e-3, checkpoint_every=4, eval_every=4,
                             eval_batch=8)
    if variant in ("cpu", "shipped"):
        return SurfaceConfig(steps=1500, batch_size=16, lr=2e-3, warmup_steps=50, eval_every=500,
                             checkpoint_every=250, log_every=20)
    if variant == "paper":  # the paper has no such head: a longer run of the same recipe
        return SurfaceConfig(steps=12_000, batch_size=16, lr=2e-3, warmup_steps=300, eval_every=1000,
                             checkpoint_every=1000, log_every=50)
    raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu, shipped or paper")


def _table(row):
    """The scene's true table plane in the depth camera: `(normal [3], offset)`."""
    R, t = np.asarray(row["depth_R"], np.float32), np.asarray(row["depth_t"], np.float32)
    n = R[:, 1]
    return n, np.float32(-n @ t)


def grid_examples(rows: list[dict], params, grid: int, batch: int = 8, progress: bool = False) -> dict:
    """`rows` (`load_frames`, with truth and `surface`) -> `inputs [N, G, G, C]`, `labels [N, G, G]`,
    `cover [N]`: `predict`'s box and mesh per frame, the true table."""
    missing = [(r["subject"], r["frame"], COVERS[r["cover"]]) for r in rows if "surface" not in r or "depth_R" not in r]
    if missing:
        raise FileNotFoundError(f"surface task: frames without surface labels or truth (write them with write_slp): "
                                f"{missing[:3]}{' ...' if len(missing) > 3 else ''}")
    pred = predict_all(params, rows, batch, progress)
    tabs = [_table(r) for r in rows]
    data = {"rgbd": stack_rows(rows, "rgbd"), "K": stack_rows(rows, "K"), "box": np.asarray(pred.box),
            "vertices": np.asarray(pred.vertices), "normal": np.stack([t[0] for t in tabs]),
            "offset": np.array([t[1] for t in tabs], np.float32), "surface": stack_rows(rows, "surface")}
    fn = jit(jax.vmap(lambda b: (surface_inputs(b["rgbd"], b["K"], b["box"], b["normal"], b["offset"], b["vertices"],
                                                grid)[0], grid_labels(b["surface"], b["box"], grid))))
    out = batched_apply(lambda b: dict(zip(("inputs", "labels"), fn(b))), data, batch)
    return {"inputs": np.asarray(out["inputs"]), "labels": np.asarray(out["labels"]),
            "cover": np.array([r["cover"] for r in rows], np.int32)}


def surface_scores(probs: np.ndarray, labels: np.ndarray, cover: np.ndarray, prefix: str = "") -> dict:
    """`probs [N, G, G, S]`, `labels [N, G, G]`, `cover [N]` -> the accuracy, each surface's
    recall (`recall_body` ...) and the accuracy per cover (`accuracy_cover2` ...)."""
    pred = np.argmax(probs, -1)
    ok = pred == labels
    res = {f"{prefix}accuracy": float(ok.mean())}
    for i, s in enumerate(SURFACES):
        m = labels == i
        res[f"{prefix}recall_{s}"] = float(ok[m].mean()) if m.any() else float("nan")
        p = pred == i
        res[f"{prefix}precision_{s}"] = float(ok[p].mean()) if p.any() else float("nan")
    res[f"{prefix}mean_recall"] = float(np.nanmean([res[f"{prefix}recall_{s}"] for s in SURFACES]))
    for i, c in enumerate(COVERS):
        if (cover == i).any():
            res[f"{prefix}accuracy_{c}"] = float(ok[cover == i].mean())
    return res


def build_task(cfg: SurfaceConfig, workdir) -> Task:
    params = load_pretrained(cfg.weights)
    train = grid_examples(split_frames(cfg.data_root, cfg.lab, "train", "surface task data_root"), params, cfg.grid)
    held = grid_examples(split_frames(cfg.val_root, cfg.lab, "val", "surface task val_root"), params, cfg.grid)
    counts = np.bincount(train["labels"].ravel(), minlength=len(SURFACES)) / train["labels"].size
    print("surface: training samples " + ", ".join(f"{s} {c:.2f}" for s, c in zip(SURFACES, counts)), file=sys.stderr)
    net = M.SurfaceNet(width=cfg.width)
    source = ArraySource({"inputs": train["inputs"], "labels": train["labels"]}, cfg.batch_size, cfg.seed)

    def init(key, batch):
        return net.init(key, batch["inputs"])

    def loss(p, bs, batch, key):
        x, y = batch["inputs"], batch["labels"]
        k1, k2, k3 = jax.random.split(key, 3)
        flip_lr, flip_ud = jax.random.bernoulli(k1), jax.random.bernoulli(k2)
        x = jnp.where(flip_lr, x[:, :, ::-1], x)
        y = jnp.where(flip_lr, y[:, :, ::-1], y)
        x = jnp.where(flip_ud, x[:, ::-1], x)
        y = jnp.where(flip_ud, y[:, ::-1], y)
        dh = jax.random.uniform(k3, (x.shape[0], 1, 1), minval=-cfg.table_jitter, maxval=cfg.table_jitter)
        x = x.at[..., 3].add(dh * 5.0 * x[..., 4])  # only where the depth is valid
        logits, _ = net.apply({"params": p}, x)
        l = M.surface_loss(logits, y, jnp.asarray(cfg.class_weights, jnp.float32)[y])
        return l, {"cross_entropy": l, "accuracy": jnp.mean(jnp.argmax(logits, -1) == y)}, {}

    def evaluate(variables):
        head = SurfaceHead(params=variables["params"], width=cfg.width, grid=cfg.grid)
        f = jit(lambda b: surface_probs(head, b))
        probs = batched_apply(lambda b: f(b["inputs"]), {"inputs": held["inputs"]}, cfg.eval_batch)
        return surface_scores(np.asarray(probs), held["labels"], held["cover"])

    def on_end(state, wd):
        head = SurfaceHead(params=jax.tree.map(np.asarray, state.params), width=cfg.width, grid=cfg.grid)
        save_surface_head(Path(wd) / "surface.npz", head, {"weights": str(cfg.weights), "steps": int(state.step),
                                                            "data_root": cfg.data_root, "val_root": cfg.val_root})

    return Task(init=init, loss=loss, data=source, evaluate=evaluate, best_metric="mean_recall", best_mode="max",
                on_end=on_end, describe="surface")
