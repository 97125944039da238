"""The SimSiam task: pretraining the depth backbone on unlabeled depth images.

    python experiments/pretrain_simsiam.py --config cpu --workdir out/runs/simsiam
    python experiments/pretrain_simsiam.py --config cpu --workdir DIR --set data_root=DEPTH_FOLDER --set num_frames=500

The data is a `DepthFolder` (16-bit PNG mm or .npy) or the depth frames of an SLP-layout
tree (labels ignored). Two views per frame from `data.augment.augment_depth`; SGD with
lr = base_lr x B / 256, momentum 0.9, weight decay 1e-4 (not on biases and norms) and a
cosine schedule. Logs the loss and `z_std`, the standard
deviation of the l2-normalised projections (about 1/sqrt(d) when healthy, 0 when
collapsed). Writes `backbone.npz` (the HRNet backbone's variables) for
`train_keypoints.py --set init=WORKDIR`.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from patient_jax import models as M
from patient_jax.data.augment import DepthAugConfig
from patient_jax.data.pipeline import DepthFrameSource, load_depth_frames
from patient_jax.train.config import TrainConfig
from patient_jax.train.loop import Task
from patient_jax.train.weights import save_variables

__all__ = ["SimSiamConfig", "get_config", "build_task", "DESCRIPTION"]

DESCRIPTION = "pretrain_simsiam: SimSiam on unlabeled depth"


@dataclasses.dataclass(frozen=True)
class SimSiamConfig(TrainConfig):
    arch: str = "w18_small"  # the HRNet backbone (as in train_keypoints.py)
    input_size: int = 256  # views are input_size x input_size
    frame_size: tuple = (256, 212)  # (H, W) frames are stored at (nearest resize)
    data_root: str = "out/slp"
    num_frames: int = 0  # 0: all frames; the ablation varies it
    depth_input: str = "table"  # the depth network's input (data.inputs): "table" or "median"
    dim: int = 2048
    pred_dim: int = 512
    base_lr: float = 0.05  # lr = base_lr * batch_size / 256
    crop_scale_min: float = 0.2
    optimizer: str = "sgd"
    momentum: float = 0.9
    weight_decay: float = 1e-4
    lr: float = 0.05  # set from base_lr in get_config; kept a field so --set works either way


def get_config(variant: str = "cpu") -> SimSiamConfig:
    if variant == "smoke":
        c = SimSiamConfig(arch="micro", input_size=32, frame_size=(64, 53), steps=12, batch_size=4,
                          checkpoint_every=4, dim=64, pred_dim=16, num_frames=16)
    elif variant == "cpu":
        c = SimSiamConfig(input_size=64, steps=300, batch_size=32, checkpoint_every=100, log_every=10, dim=512,
                          pred_dim=128, warmup_steps=20)
    elif variant == "paper":
        c = SimSiamConfig(arch="w32", input_size=256, frame_size=(512, 424), steps=40_000, batch_size=256,
                          checkpoint_every=2000, log_every=50)
    else:
        raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu or paper")
    return dataclasses.replace(c, lr=c.base_lr * c.batch_size / 256)


def build_task(cfg: SimSiamConfig, workdir) -> Task:
    if cfg.arch not in M.HRNET_ARCHS:
        raise ValueError(f"arch must be one of {sorted(M.HRNET_ARCHS)}, got {cfg.arch!r}")
    frames = load_depth_frames(cfg.data_root, cfg.num_frames or None, tuple(cfg.frame_size), seed=cfg.seed,
                               depth_input=cfg.depth_input)
    aug = DepthAugConfig(out_size=(cfg.input_size, cfg.input_size), crop_scale=(cfg.crop_scale_min, 1.0))
    source = DepthFrameSource(frames, cfg.batch_size, aug, seed=cfg.seed, depth_input=cfg.depth_input)
    model = M.SimSiam(M.hrnet(cfg.arch, num_joints=0), dim=cfg.dim, pred_dim=cfg.pred_dim)

    def init(key, batch):
        return model.init(key, batch["view1"][:2], batch["view2"][:2])

    def loss(params, bs, batch, key):
        (out, _), upd = model.apply({"params": params, "batch_stats": bs}, batch["view1"], batch["view2"],
                                    train=True, mutable=["batch_stats"])
        l = M.simsiam_loss(**out)
        z = out["z1"] / jnp.linalg.norm(out["z1"], axis=-1, keepdims=True)
        z_std = jnp.mean(jnp.std(jax.lax.stop_gradient(z), axis=0))
        return l, {"simsiam": l, "z_std": z_std, "z_std_healthy": jnp.asarray(1.0 / cfg.dim ** 0.5)}, upd["batch_stats"]

    def on_end(state, wd):
        path = save_variables(Path(wd) / "backbone.npz", jax.device_get(state.variables), prefix="backbone/")
        print(f"simsiam: wrote the backbone to {path}", file=sys.stderr)

    return Task(init=init, loss=loss, data=source, on_end=on_end, describe="simsiam")

