"""The regressor task: the self-supervised mesh regressor on synthetic (heatmaps -> SMPL) pairs made on the fly.

    python experiments/train_regressor.py --config cpu --workdir out/runs/regressor

Pairs come straight from the jitted generator (`data_synth.PairStream`; 330,000 an epoch).
With `noise_from` (a `detector_errors.npz` of `experiments/measure_detectors.py`: the shipped
detectors' fused errors and confidences on validation frames), a share `residual_ratio` of the
pairs draws its input heatmaps from those measured errors, with amplitudes from the measured
confidences (as `predict` draws them); the rest keeps the synthetic augmentation.
Losses (weights in the config): root-centred vertices and joints through the
differentiable SMPL, 2D keypoint reprojection through the weak-perspective camera,
rotation matrices, betas. `augment=false` trains on clean heatmaps (the ablation). The
root rotation is learnt in the crop camera's frame (`losses.camera_frame_targets`).
Evaluation on a fixed held-out set of pairs (its own seed) with clean keypoint heatmaps:
MPJPE and PA-MPJPE of the 14 keypoints and PVE-T-SC, in mm.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import numpy as np

import data_synth as ds
import smpl
from patient_jax import models as M
from patient_jax.data.pipeline import held_out_pairs, pair_config, read_residuals
from patient_jax.infer.batching import batched_apply
from patient_jax.metrics import mpjpe_3d, pa_mpjpe, pve_t_sc
from patient_jax.train.config import TrainConfig
from patient_jax.train.losses import camera_frame_targets, regressor_losses
from patient_jax.train.loop import Task
from patient_jax.xla import jit

__all__ = ["RegressorConfig", "get_config", "pairs", "build_model", "build_task", "DESCRIPTION"]

DESCRIPTION = "train_regressor: mesh regressor on synthetic pairs"


@dataclasses.dataclass(frozen=True)
class RegressorConfig(TrainConfig):
    body_model: str = "open"  # "open" or an SMPL .pkl/.npz path
    arch: str = "resnet18"  # "resnet18", "small" (half-width trunk, the shipped weights') or "tiny"
    heatmap_size: int = 64
    epoch_size: int = 330_000
    eval_pairs: int = 512
    eval_seed: int = 10_007
    w_vertices: float = 1.0
    w_joints3d: float = 1.0
    w_keypoints2d: float = 1.0
    w_rotmat: float = 0.1
    w_betas: float = 0.01
    vertex_stride: int = 1  # every n-th vertex in the vertex loss
    bank_path: str = ""  # optional AMASS / STRAPS pose bank (.npz)
    fixed_pairs: int = 0  # > 0: train on this many fixed pairs, repeated (for overfitting checks)
    augment: bool = True  # false: train on clean heatmaps (no jitter, dropout, swaps, outliers; the ablation)
    noise_from: str = ""  # detector_errors.npz: measured residuals the pairs' input noise is drawn from
    residual_ratio: float = 0.8  # with noise_from: the share of pairs drawn from them
    eval_batch: int = 64

    def __post_init__(self):
        super().__post_init__()
        if self.arch not in M.REGRESSOR_ARCHS:
            raise ValueError(f"RegressorConfig: arch must be one of {sorted(M.REGRESSOR_ARCHS)}, got {self.arch!r}")
        if not 0 <= self.residual_ratio <= 1:
            raise ValueError(f"RegressorConfig: residual_ratio must be in [0, 1], got {self.residual_ratio}")
        if self.heatmap_size % 32:
            raise ValueError(f"RegressorConfig: heatmap_size must be a multiple of 32, got {self.heatmap_size}")


def get_config(variant: str = "cpu") -> RegressorConfig:
    if variant == "smoke":
        # no vertex term: skinning the whole mesh triples the compile; tests check that term apart
        return RegressorConfig(arch="tiny", heatmap_size=32, steps=12, batch_size=8, checkpoint_every=4,
                               eval_every=6, eval_pairs=16, eval_batch=16, vertex_stride=8, lr=1e-3,
                               w_vertices=0.0)
    if variant == "cpu":
        # ResNet-18 at 64 x 64 x 14, batch 64: about 1.8 s a step on 2 cores (the SMPL losses included)
        return RegressorConfig(steps=500, batch_size=64, lr=5e-4, warmup_steps=25, eval_every=125,
                               checkpoint_every=125, log_every=10, vertex_stride=4, min_lr_ratio=0.05)
    if variant == "shipped":
        # the weights inside the package (patient_jax/pretrained): the half-width regressor, 5,200
        # steps of 64 (332,800 pairs, one paper epoch of 330,000; 31.6 minutes alone on 2 cores in
        # out/repro24, 175 pairs/s; 82 in the shipped plan's first record); reproduce.py adds the
        # detectors' measured errors (noise_from=...)
        return RegressorConfig(arch="small", steps=5200, batch_size=64, lr=5e-4, warmup_steps=50, eval_every=400,
                               checkpoint_every=200, log_every=20, vertex_stride=4, min_lr_ratio=0.05)
    if variant == "paper":
        return RegressorConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=1000, eval_every=5000,
                               checkpoint_every=5000, log_every=50, eval_pairs=4096)
    raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu, shipped or paper")


def pairs(cfg: RegressorConfig, clean: bool = False, conf_ref: float = 0.0) -> ds.PairConfig:
    """The run's synthetic pairs (`data.pipeline.pair_config` at its heatmap size)."""
    ratio = cfg.residual_ratio if cfg.noise_from else 0.0
    return pair_config(cfg.heatmap_size, clean, ratio, conf_ref)


def build_model(cfg) -> M.MeshRegressor:
    return M.regressor(cfg.arch)


def build_task(cfg: RegressorConfig, workdir) -> Task:
    body = smpl.load(cfg.body_model)
    bank = ds.poses.load_pose_bank(cfg.bank_path) if cfg.bank_path else None
    res = read_residuals(cfg.noise_from) if cfg.noise_from and cfg.augment else None
    if res is not None:
        print(f"input noise from {cfg.noise_from}: {len(res['error'])} measured frames, conf_ref "
              f"{res['conf_ref']:.4f}, {cfg.residual_ratio:.0%} of the pairs", file=sys.stderr)
    stream = ds.PairStream(body, pairs(cfg, clean=not cfg.augment, conf_ref=res["conf_ref"] if res else 0.0),
                           seed=cfg.seed, epoch_size=cfg.epoch_size, batch_size=cfg.batch_size, pose_bank=bank,
                           residuals=None if res is None else {k: res[k] for k in ("error", "confidence")})
    data = _FixedPairs(stream, cfg.fixed_pairs, cfg.batch_size) if cfg.fixed_pairs else stream
    # the held-out set: pairs of its own seed through the training stream's compiled sampler,
    # their heatmaps redrawn from the exact keypoints (the same set the clean config samples)
    test = held_out_pairs(body, cfg.heatmap_size, cfg.eval_seed, cfg.eval_pairs, cfg.batch_size)
    net = build_model(cfg)
    weights = {"vertices": cfg.w_vertices, "joints3d": cfg.w_joints3d, "keypoints2d": cfg.w_keypoints2d,
               "rotmat": cfg.w_rotmat, "betas": cfg.w_betas}

    def init(key, batch):
        k1, k2 = jax.random.split(key)
        return net.init({"params": k1, "dropout": k2}, batch["heatmaps"][:1])

    def loss(params, bs, batch, key):
        (out, _), upd = net.apply({"params": params, "batch_stats": bs}, batch["heatmaps"], train=True,
                                  mutable=["batch_stats"], rngs={"dropout": key})
        tgt = {**camera_frame_targets(batch), "betas": batch["betas"], "keypoints2d": batch["keypoints2d"],
               "visible": batch["visible"]}
        total, terms = regressor_losses(body, out, tgt, weights, cfg.heatmap_size, cfg.vertex_stride)
        return total, terms, upd["batch_stats"]

    @jit
    def predict(variables, b):
        out, _ = net.apply(variables, b["heatmaps"])
        o = smpl.forward(body, out["betas"], out["rotmat"])
        return {"keypoints3d": smpl.keypoints(body, o), "betas": out["betas"]}

    tgt_kp = test["keypoints3d"]

    def evaluate(variables):
        p = batched_apply(lambda b: predict(variables, b), {"heatmaps": test["clean_heatmaps"]}, cfg.eval_batch)
        return {"mpjpe_mm": 1000 * float(np.mean(mpjpe_3d(p["keypoints3d"], tgt_kp))),
                "pa_mpjpe_mm": 1000 * float(np.mean(pa_mpjpe(p["keypoints3d"], tgt_kp))),
                "pve_t_sc_mm": 1000 * float(np.mean(pve_t_sc(body, p["betas"], test["betas"])))}

    return Task(init=init, loss=loss, data=data, evaluate=evaluate, best_metric="mpjpe_mm", describe="regressor")


class _FixedPairs:
    """The first `n` pairs of epoch 0, again every epoch."""

    def __init__(self, stream, n, batch_size):
        if n < batch_size or n % batch_size:
            raise ValueError(f"fixed_pairs ({n}) must be a multiple of batch_size ({batch_size})")
        self.stream, self.spe, self.B = stream, n // batch_size, batch_size

    def position(self, step):
        e, b = divmod(int(step), self.spe)
        return {"epoch": e, "example": b * self.B}

    def batch(self, step, lo, hi):
        return self.stream.batch(int(step) % self.spe, lo, hi)

