"""The keypoint task: an HRNet detector (RGB or depth) on SLP-layout crops.

    python experiments/train_keypoints.py --config cpu --workdir out/runs/depth --set modality=depth
    python experiments/train_keypoints.py --config cpu --workdir out/runs/depth_ssl \
        --set modality=depth --set init=out/runs/simsiam        # from a SimSiam backbone

Gaussian targets (sigma 2 on the 64 x 64 grid for 256 input, scaled), the spatial
cross-entropy (`loss="softmax"`: the `cpu` and `shipped` variants) or the heatmap MSE
(HRNet's recipe: `paper`) over all 14 joints (`use_visible=true` weights by the label flag), rotation / scale / flip / colour-jitter
augmentation, and for depth offset / scale / noise / holes / dropout patches. The depth
network sees the height above the frame's fitted mattress plane and a validity channel
(`depth_input="table"`, `data.inputs`), or the v1 weights' crop-median input ("median").
With `crop_jitter` (a `finder_errors.json` of `experiments/measure_finder.py`, measured on the
validation split), the training crops are cut from crops cached with `crop_context` around
them, their centre and side jittered as the patient finder errs. It trains on the danaLab training split (1-80) and evaluates 2D MPJPE
(depth-frame px) and PCK@0.3 on the validation split (81-90) every `eval_every` steps; the
best checkpoint by that MPJPE is kept. The test split (91-102) is never read here: it is for
the final figures (`experiments/evaluate.py`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from data_synth.slp_layout import COVERS
from patient_jax import models as M
from patient_jax.data.augment import AugConfig
from patient_jax.data.inputs import check_depth_input
from patient_jax.data.pipeline import CropCache, KeypointSource, eval_inputs, read_jitter
from patient_jax.infer.batching import batched_apply
from patient_jax.infer.bundles import is_bundle
from patient_jax.metrics import keypoint_errors, summarise_keypoints
from patient_jax.train.config import TrainConfig
from patient_jax.train.losses import heatmap_cross_entropy, heatmap_mse
from patient_jax.train.loop import Task
from patient_jax.train.weights import load_init
from patient_jax.xla import jit

__all__ = ["KeypointConfig", "get_config", "build_model", "build_task", "DESCRIPTION"]

DESCRIPTION = "train_keypoints: HRNet heatmaps on SLP-layout crops"


@dataclasses.dataclass(frozen=True)
class KeypointConfig(TrainConfig):
    modality: str = "depth"  # "rgb" or "depth"
    arch: str = "w18_small"  # models.HRNET_ARCHS
    input_size: int = 256
    data_root: str = "out/slp"
    lab: str = "danaLab"
    covers: tuple = COVERS
    val_covers: tuple = COVERS
    train_split: str = "train"  # danaLab 1-80
    eval_split: str = "val"  # danaLab 81-90: the evaluation and the best checkpoint
    label_fraction: float = 1.0
    use_visible: bool = False  # weight the loss by the label's flag row
    sigma: float = 0.0  # heatmap px; 0: 2 * (heatmap size / 64)
    # "mse": heatmap MSE (HRNet's recipe); "softmax": spatial cross-entropy on logits (the
    # HRNet head="softmax"), which learns in hundreds of steps where the MSE first predicts zero
    loss: str = "mse"
    init: str = ""  # a SimSiam run folder or backbone .npz; or a bundle (or shipped name) to fine-tune
    rotation: float = 30.0
    scale: float = 0.25
    flip_prob: float = 0.5
    color_jitter: float = 0.3
    augment: bool = True
    eval_batch: int = 32
    depth_input: str = "table"  # the depth network's input (data.inputs): "table" or "median"
    depth_offset: float = 0.0  # depth augmentation (data.augment.AugConfig): metres +-
    depth_scale: float = 0.0
    depth_noise: float = 0.0
    hole_fraction: float = 0.0
    patch_prob: float = 0.0
    crop_jitter: str = ""  # finder_errors.json: the crops' shift and scale jitter drawn from it
    crop_context: float = 1.5  # with crop_jitter: the cached crops' side over the nominal one

    def __post_init__(self):
        super().__post_init__()
        if self.modality not in ("rgb", "depth"):
            raise ValueError(f"KeypointConfig: modality must be 'rgb' or 'depth', got {self.modality!r}")
        if self.arch not in M.HRNET_ARCHS:
            raise ValueError(f"KeypointConfig: arch must be one of {sorted(M.HRNET_ARCHS)}, got {self.arch!r}")
        if self.loss not in ("mse", "softmax"):
            raise ValueError(f"KeypointConfig: loss must be 'mse' or 'softmax', got {self.loss!r}")
        if self.input_size % 32:
            raise ValueError(f"KeypointConfig: input_size must be a multiple of 32, got {self.input_size}")
        check_depth_input(self.depth_input, "KeypointConfig")
        if self.crop_context < 1:
            raise ValueError(f"KeypointConfig: crop_context must be >= 1, got {self.crop_context}")
        for name in ("train_split", "eval_split"):
            if getattr(self, name) not in ("train", "val"):
                raise ValueError(f"KeypointConfig: {name} must be 'train' or 'val', got {getattr(self, name)!r} (the "
                                 f"test split is for the final figures, never for training or choosing)")


def get_config(variant: str = "cpu") -> KeypointConfig:
    if variant == "smoke":
        # augmentation off: it has its own tests, and its compile would dominate the smoke run
        return KeypointConfig(arch="micro", input_size=32, sigma=1.0, steps=12, batch_size=4, checkpoint_every=4,
                              eval_every=6, augment=False,
                              lr=2e-3, warmup_steps=2, eval_batch=8)
    if variant == "cpu":
        # the shipped weights' recipe at 64 x 64 (16 x 16 heatmaps, sigma 1; about 55 examples/s on 2
        # cores) for reproduce.py's many runs: spatial cross-entropy (the MSE collapsed to near-zero
        # heatmaps at this scale), the table-referenced depth input with depth augmentation; the plan
        # adds the finder's crop jitter (crop_jitter=...) and trains on the randomised scenes.
        # 1,500 steps: 33 epochs of the 1,440 training crops
        return KeypointConfig(arch="w18_small", input_size=64, sigma=1.0, loss="softmax", steps=1500, batch_size=32,
                              lr=2e-3, warmup_steps=50, eval_every=250, checkpoint_every=250, log_every=10,
                              min_lr_ratio=0.02, depth_offset=0.03, depth_scale=0.05, depth_noise=0.01,
                              hole_fraction=0.03, patch_prob=0.3)
    if variant == "shipped":
        # the weights inside the package (patient_jax/pretrained): W18-small at 96 x 96 (24 x 24
        # heatmaps), spatial cross-entropy, the table-referenced depth input with depth
        # augmentation; about 22 examples/s on 2 cores. reproduce.py --plan shipped fine-tunes the
        # v1 detectors (init=synthetic-small-v1: 900 steps on the fixed lab) for 400 steps (9 epochs
        # of the 1,440 randomised crops) and adds the finder's measured crop jitter (crop_jitter=...)
        return KeypointConfig(arch="w18_small", input_size=96, sigma=1.5, loss="softmax", steps=400, batch_size=32,
                              lr=2e-3, warmup_steps=50, eval_every=200, checkpoint_every=200, log_every=10,
                              min_lr_ratio=0.02, depth_offset=0.03, depth_scale=0.05, depth_noise=0.01,
                              hole_fraction=0.03, patch_prob=0.3)
    if variant == "paper":
        # HRNet-W32 at 256 x 256; Adam 1e-3, about 210 epochs of SLP's 12,150 training frames
        return KeypointConfig(arch="w32", input_size=256, steps=80_000, batch_size=32, lr=1e-3, warmup_steps=1000,
                              eval_every=2000, checkpoint_every=2000, log_every=50, min_lr_ratio=0.01, eval_batch=64)
    raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu, shipped or paper")


def build_model(cfg) -> M.HRNet:
    return M.hrnet(cfg.arch, num_joints=14, head="softmax" if cfg.loss == "softmax" else "linear")


def build_task(cfg: KeypointConfig, workdir) -> Task:
    cache_dir = Path(workdir) / "data_cache"
    jitter = read_jitter(cfg.crop_jitter) if cfg.crop_jitter else {}
    context = cfg.crop_context if jitter else 1.0
    if jitter:
        print(f"crop jitter from {cfg.crop_jitter}: {jitter}", file=sys.stderr)
    train = CropCache(cfg.data_root, split=cfg.train_split, lab=cfg.lab, covers=cfg.covers,
                      size=int(round(cfg.input_size * context)), context=context, cache_dir=cache_dir)
    val = CropCache(cfg.data_root, split=cfg.eval_split, lab=cfg.lab, covers=cfg.val_covers, size=cfg.input_size,
                    cache_dir=cache_dir)
    aug = AugConfig(rotation=cfg.rotation, scale=cfg.scale, flip_prob=cfg.flip_prob, brightness=cfg.color_jitter,
                    contrast=cfg.color_jitter, saturation=cfg.color_jitter, enabled=cfg.augment, context=context,
                    out_size=cfg.input_size, depth_offset=cfg.depth_offset, depth_scale=cfg.depth_scale,
                    depth_noise=cfg.depth_noise, hole_fraction=cfg.hole_fraction, patch_prob=cfg.patch_prob, **jitter)
    source = KeypointSource(train, cfg.modality, cfg.batch_size, seed=cfg.seed, sigma=cfg.sigma or None, aug=aug,
                            label_fraction=cfg.label_fraction, use_visible=cfg.use_visible,
                            depth_input=cfg.depth_input)
    model = build_model(cfg)
    val_x = eval_inputs(val, cfg.modality, cfg.depth_input)

    def init(key, batch):
        return model.init(key, batch["image"][:1])

    def loss(params, bs, batch, key):
        (hm, aux), upd = model.apply({"params": params, "batch_stats": bs}, batch["image"], train=True,
                                mutable=["batch_stats"])
        mse = heatmap_mse(hm, batch["heatmaps"], batch["weights"])
        if cfg.loss == "softmax":
            ce = heatmap_cross_entropy(aux["logits"], batch["heatmaps"], batch["weights"])
            return ce, {"heatmap_mse": mse, "heatmap_ce": ce}, upd["batch_stats"]
        return mse, {"heatmap_mse": mse}, upd["batch_stats"]

    apply = jit(lambda v, b: {"heatmaps": model.apply(v, b["image"])[0]})

    def evaluate(variables):
        hm = batched_apply(lambda b: apply(variables, b), {"image": val_x}, cfg.eval_batch)["heatmaps"]
        xy = M.decode_keypoints(hm, val.arrays["box"])
        return summarise_keypoints(keypoint_errors(xy, val.arrays["joints_frame"]), val.arrays["cover"])

    init_from = None
    if cfg.init:
        bundle = is_bundle(cfg.init)
        src_cfg = Path(cfg.init) / "config.json"
        if cfg.modality == "depth" and src_cfg.is_file() and not bundle:
            src_input = json.loads(src_cfg.read_text()).get("depth_input", "median")
            if src_input != cfg.depth_input:
                raise ValueError(f"init: {cfg.init} was trained on depth_input={src_input!r}, this run uses "
                                 f"{cfg.depth_input!r}; pretrain on the same input")

        def transfer_init(variables):
            # a bundle: its detector of this modality, whole (fine-tuning); a depth stem of another
            # input (v1's crop-median height, 1 channel, in the same 0.25 m unit) fills the height
            # channel of this one, the validity channel starting at 0; the report lists it
            src = load_init(cfg.init, cfg.modality if bundle else None)
            prefix = "backbone" if "backbone" in src.get("params", {}) else ""
            new, report = M.transfer_params(src, variables, prefix, "", widen_inputs=bundle)
            print(f"init from {cfg.init}:\n{report}", file=sys.stderr)
            if not report.matched:
                raise ValueError(f"init: nothing in {cfg.init} matches this {cfg.arch} model:\n{report}")
            return new

        init_from = transfer_init
    return Task(init=init, loss=loss, data=source, evaluate=evaluate, best_metric="mpjpe_px", best_mode="min",
                init_from=init_from, describe=f"keypoints-{cfg.modality}")

