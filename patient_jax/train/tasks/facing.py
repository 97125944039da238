"""The facing task: `models.FacingNet` learns which way the head faces (refine's front-back evidence).

    python experiments/train_facing.py --config cpu --workdir out/runs/facing \
        --set data_root=out/facing/train --set val_root=out/val/A

The frames are `write_slp` roots with their truth (`synth.npz`). Each frame is run through
`predict` with `weights` once, for its 2D keypoints, as `refine` sees them; `infer.facing.
head_crop` cuts the crop around the head and `infer.facing.head_facing` of the true pose (the
table's normal is the table frame's y) is the label: the cosine between the face's direction and
up. Training: the squared error, each batch's crops mirrored left-right at random (a mirrored
head faces the same way up or down), the depth channel scaled by up to `depth_jitter`. The
evaluation, on `val_root` (danaLab validation subjects only): the mean squared error, the sign's
accuracy where the truth is clearly up or down (|cosine| > 0.5), and that accuracy per cover. At
the end the last checkpoint is exported as `facing.npz` (`infer.facing.save_facing_head`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth.slp_layout import COVERS
from patient_jax import models as M
from patient_jax.data.frames import split_frames, stack_rows
from patient_jax.data.pipeline import ArraySource
from patient_jax.infer.batching import batched_apply, predict_all
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.facing import FacingHead, facing_of, head_crop, head_facing, save_facing_head
from patient_jax.train.config import TrainConfig
from patient_jax.train.loop import Task
from patient_jax.xla import jit

__all__ = ["FacingConfig", "get_config", "build_task", "crop_examples", "facing_scores", "true_facing", "DESCRIPTION"]

DESCRIPTION = "train_facing: which way the head faces (up, down, to the side)"
CLEAR = 0.5  # |cosine| above this: clearly face up or face down, where the sign's accuracy is scored


@dataclasses.dataclass(frozen=True)
class FacingConfig(TrainConfig):
    data_root: str = "out/facing/train"
    val_root: str = "out/val/A"
    lab: str = "danaLab"
    weights: str = "synthetic-small"  # predict's bundle: the keypoints the crops are cut around
    width: int = 16
    size: int = 32
    eval_batch: int = 32
    depth_jitter: float = 0.2  # the depth channel scaled by 1 +- this

    def __post_init__(self):
        super().__post_init__()
        if self.size < 8 or self.width < 1:
            raise ValueError(f"FacingConfig: size must be >= 8 and width >= 1, got {self.size}, {self.width}")
        if not 0 <= self.depth_jitter < 1:
            raise ValueError(f"FacingConfig: depth_jitter must be in [0, 1), got {self.depth_jitter}")


def get_config(variant: str = "cpu") -> FacingConfig:
    if variant == "smoke":
        return FacingConfig(steps=8, batch_size=8, width=4, size=16, lr=3e-3, checkpoint_every=4, eval_every=4,
                            eval_batch=8)
    if variant in ("cpu", "shipped"):
        return FacingConfig(steps=3000, batch_size=32, lr=2e-3, warmup_steps=100, eval_every=500,
                            checkpoint_every=500, log_every=50)
    if variant == "paper":  # the paper has no such head: a longer run of the same recipe
        return FacingConfig(steps=20_000, batch_size=32, lr=2e-3, warmup_steps=500, eval_every=2000,
                            checkpoint_every=2000, log_every=100)
    raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu, shipped or paper")


def true_facing(rows: list[dict], body: smpl.BodyModel) -> np.ndarray:
    """`[N]` the true head's facing (`head_facing` in the table frame, whose y is up) of `rows`
    (`load_frames`', with synth.npz's pose, transl, betas)."""
    missing = sorted({k for r in rows for k in ("pose", "transl", "betas") if k not in r})
    if missing:
        raise FileNotFoundError(f"facing task: the frames lack the ground truth {missing} (write them with write_slp)")
    pose, transl, betas = (np.stack([r[k] for r in rows]) for k in ("pose", "transl", "betas"))
    o = smpl.forward(body, betas, pose, transl)
    return np.asarray(head_facing(o.transforms, jnp.array([0.0, 1.0, 0.0])), np.float32)


def crop_examples(rows: list[dict], params, size: int, batch: int = 8, progress: bool = False) -> dict:
    """`rows` -> `crops [N, P, P, C]` around `predict`'s keypoints, `facing [N]` (the truth), `cover [N]`."""
    labels = true_facing(rows, params.body)
    pred = predict_all(params, rows, batch, progress)
    data = {"rgbd": stack_rows(rows, "rgbd"), "keypoints": np.asarray(pred.keypoints)}
    fn = jit(jax.vmap(lambda r, k: head_crop(r, k, size)))
    crops = batched_apply(lambda b: fn(b["rgbd"], b["keypoints"]), data, batch)
    return {"crops": np.asarray(crops), "facing": labels, "cover": np.array([r["cover"] for r in rows], np.int32)}


def facing_scores(pred: np.ndarray, truth: np.ndarray, cover: np.ndarray, prefix: str = "") -> dict:
    """`pred [N]`, `truth [N]` (cosines), `cover [N]` -> `mse`, `sign_accuracy` (where |truth| >
    `CLEAR`) and `sign_accuracy_{cover}`."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    clear = np.abs(truth) > CLEAR
    ok = np.sign(pred) == np.sign(truth)
    res = {f"{prefix}mse": float(np.mean((pred - truth) ** 2)),
           f"{prefix}sign_accuracy": float(ok[clear].mean()) if clear.any() else float("nan")}
    for i, c in enumerate(COVERS):
        m = clear & (cover == i)
        if m.any():
            res[f"{prefix}sign_accuracy_{c}"] = float(ok[m].mean())
    return res


def build_task(cfg: FacingConfig, workdir) -> Task:
    params = load_pretrained(cfg.weights)
    train = crop_examples(split_frames(cfg.data_root, cfg.lab, "train", "facing task data_root"), params, cfg.size)
    held = crop_examples(split_frames(cfg.val_root, cfg.lab, "val", "facing task val_root"), params, cfg.size)
    up = np.mean(train["facing"] > CLEAR), np.mean(train["facing"] < -CLEAR)
    print(f"facing: {len(train['facing'])} training crops, {up[0]:.2f} face up, {up[1]:.2f} face down",
          file=sys.stderr)
    net = M.FacingNet(width=cfg.width)
    source = ArraySource({"crops": train["crops"], "facing": train["facing"]}, cfg.batch_size, cfg.seed)

    def init(key, batch):
        return net.init(key, batch["crops"])

    def loss(p, bs, batch, key):
        x, y = batch["crops"], batch["facing"]
        k1, k2 = jax.random.split(key)
        flip = jax.random.bernoulli(k1, 0.5, (x.shape[0], 1, 1, 1))
        x = jnp.where(flip, x[:, :, ::-1], x)
        s = 1.0 + jax.random.uniform(k2, (x.shape[0], 1, 1), minval=-cfg.depth_jitter, maxval=cfg.depth_jitter)
        x = x.at[..., 3].multiply(s)
        out, _ = net.apply({"params": p}, x)
        l = M.facing_loss(out, y)
        return l, {"mse": l, "sign_accuracy": jnp.mean(jnp.sign(out) == jnp.sign(y))}, {}

    def evaluate(variables):
        head = FacingHead(params=variables["params"], width=cfg.width, size=cfg.size)
        f = jit(lambda b: facing_of(head, b))
        pred = batched_apply(lambda b: f(b["crops"]), {"crops": held["crops"]}, cfg.eval_batch)
        return facing_scores(np.asarray(pred), held["facing"], held["cover"])

    def on_end(state, wd):
        head = FacingHead(params=jax.tree.map(np.asarray, state.params), width=cfg.width, size=cfg.size)
        save_facing_head(Path(wd) / "facing.npz", head, {"weights": str(cfg.weights), "steps": int(state.step),
                                                          "data_root": cfg.data_root, "val_root": cfg.val_root})

    return Task(init=init, loss=loss, data=source, evaluate=evaluate, best_metric="mse", best_mode="min",
                on_end=on_end, describe="facing")
