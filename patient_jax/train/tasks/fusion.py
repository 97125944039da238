"""The fusion task: the RGB and depth detectors frozen, the attentive fusion classifier trained.

    python experiments/train_fusion.py --config cpu --workdir out/runs/fusion \
        --set rgb_run=out/runs/rgb --set depth_run=out/runs/depth

Both detectors (the last checkpoints of two `train_keypoints.py` runs) are frozen, so their
last-stage features and heatmaps are computed once. The classifier learns `fusion_labels`
(1 where the RGB branch's mean error is lower) with `fusion_loss`; the score s weights
`s H_rgb + (1 - s) H_depth`. Its labels come from crops neither detector was trained on: the
validation split's `train_subjects` (danaLab 81-85); the evaluation (and the best checkpoint)
is on the other validation subjects, `eval_subjects` (86-90): the fused error against each
branch's, overall and per cover. The test split is never read here.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from data_synth.slp_layout import split_subjects
from patient_jax import models as M
from patient_jax.data.pipeline import ArraySource, CropCache, eval_inputs
from patient_jax.infer.batching import batched_apply
from patient_jax.infer.runs import load_keypoint_run
from patient_jax.metrics import keypoint_errors, summarise_keypoints
from patient_jax.train.config import TrainConfig
from patient_jax.train.loop import Task
from patient_jax.xla import jit

__all__ = ["FusionConfig", "get_config", "build_task", "frame_errors", "DESCRIPTION"]

DESCRIPTION = "train_fusion: attentive RGB-D fusion"


@dataclasses.dataclass(frozen=True)
class FusionConfig(TrainConfig):
    rgb_run: str = "out/runs/rgb"
    depth_run: str = "out/runs/depth"
    data_root: str = ""  # "": the detectors' data_root
    dim: int = 128
    heads: int = 4
    grid: int = 8
    hidden: int = 128
    eval_batch: int = 32
    # validation-split subjects (neither detector trained on them): the labels, and the evaluation
    train_subjects: tuple = tuple(range(81, 86))
    eval_subjects: tuple = tuple(range(86, 91))

    def __post_init__(self):
        super().__post_init__()
        val = set(split_subjects("danaLab", "val"))
        for name in ("train_subjects", "eval_subjects"):
            ids = [int(s) for s in getattr(self, name)]
            if not ids or not set(ids) <= val:
                raise ValueError(f"FusionConfig: {name} must be danaLab validation subjects ({min(val)}-{max(val)}: "
                                 f"the detectors never trained on them; the test split is for the final figures), "
                                 f"got {ids}")
        if set(self.train_subjects) & set(self.eval_subjects):
            raise ValueError(f"FusionConfig: train_subjects and eval_subjects share "
                             f"{sorted(set(self.train_subjects) & set(self.eval_subjects))}")


def get_config(variant: str = "cpu") -> FusionConfig:
    if variant == "smoke":
        return FusionConfig(steps=12, batch_size=4, checkpoint_every=4, eval_every=6, dim=16, heads=2, grid=4,
                            hidden=16, lr=3e-3, eval_batch=8, train_subjects=(81,), eval_subjects=(82,))
    if variant in ("cpu", "shipped"):  # shipped: the same recipe on the shipped detectors
        return FusionConfig(steps=600, batch_size=32, lr=5e-4, weight_decay=0.01, optimizer="adamw",
                            warmup_steps=30, eval_every=150, checkpoint_every=150, log_every=10)
    if variant == "paper":
        return FusionConfig(steps=20_000, batch_size=32, lr=5e-4, weight_decay=0.01, optimizer="adamw",
                            warmup_steps=500, eval_every=1000, checkpoint_every=1000, log_every=50)
    raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu, shipped or paper")


def frame_errors(heatmaps: np.ndarray, arrays: dict) -> dict:
    """A detector's heatmaps `[N, h, h, K]` on cached crops -> `keypoints [N, K, 2]` in the depth
    frame and the per-example `mpjpe_px`, `pck03` (`metrics.keypoint_errors`)."""
    xy = M.decode_keypoints(heatmaps, arrays["box"])
    return {"keypoints": xy, **keypoint_errors(xy, arrays["joints_frame"])}


def build_task(cfg: FusionConfig, workdir) -> Task:
    m_rgb, v_rgb, c_rgb = load_keypoint_run(cfg.rgb_run, "rgb")
    m_dep, v_dep, c_dep = load_keypoint_run(cfg.depth_run, "depth")
    if c_rgb["input_size"] != c_dep["input_size"]:
        raise ValueError(f"the detectors' input sizes differ: rgb {c_rgb['input_size']}, depth {c_dep['input_size']}")
    root = cfg.data_root or c_dep["data_root"]
    size = c_dep["input_size"]
    cache_dir = Path(workdir) / "data_cache"
    caches = {s: CropCache(root, split="val", lab=c_dep.get("lab", "danaLab"), subjects=subjects, size=size,
                           cache_dir=cache_dir)
              for s, subjects in (("train", cfg.train_subjects), ("eval", cfg.eval_subjects))}
    apply_r = jit(lambda b: m_rgb.apply(v_rgb, b["image"]))
    apply_d = jit(lambda b: m_dep.apply(v_dep, b["image"]))

    def branch_outputs(split):
        c = caches[split]
        r = batched_apply(lambda b: (lambda o: {"hm": o[0], "f": o[1]["features"]})(apply_r(b)),
                          {"image": eval_inputs(c, "rgb")}, cfg.eval_batch)
        d = batched_apply(lambda b: (lambda o: {"hm": o[0], "f": o[1]["features"]})(apply_d(b)),
                          {"image": eval_inputs(c, "depth", c_dep.get("depth_input", "median"))}, cfg.eval_batch)
        er, ed = frame_errors(r["hm"], c.arrays), frame_errors(d["hm"], c.arrays)
        label = np.asarray(M.fusion_labels(er["keypoints"], ed["keypoints"], c.arrays["joints_frame"],
                                           np.ones(c.arrays["visible"].shape, np.float32)))
        return {"feat_rgb": r["f"], "feat_depth": d["f"], "hm_rgb": r["hm"], "hm_depth": d["hm"], "label": label}, er, ed

    train, _, _ = branch_outputs("train")
    held, er_held, ed_held = branch_outputs("eval")
    print(f"fusion: labels: RGB better on {train['label'].mean():.2f} of the training crops, "
          f"{held['label'].mean():.2f} of the evaluation crops", file=sys.stderr)
    fusion = M.AttentiveFusion(dim=cfg.dim, heads=cfg.heads, grid=cfg.grid, hidden=cfg.hidden)
    source = ArraySource(train, cfg.batch_size, cfg.seed)

    def init(key, batch):
        return fusion.init(key, batch["feat_rgb"], batch["feat_depth"], batch["hm_rgb"], batch["hm_depth"])

    def loss(params, bs, batch, key):
        _, aux = fusion.apply({"params": params}, batch["feat_rgb"], batch["feat_depth"], batch["hm_rgb"],
                              batch["hm_depth"])
        l = M.fusion_loss(aux["logit"], batch["label"])
        acc = jnp.mean((aux["logit"] > 0) == (batch["label"] > 0.5))
        return l, {"bce": l, "accuracy": acc}, {}

    apply_f = jit(lambda v, b: (lambda o: {"hm": o[0], "score": o[1]["score"]})(
        fusion.apply(v, b["feat_rgb"], b["feat_depth"], b["hm_rgb"], b["hm_depth"])))
    cover = caches["eval"].arrays["cover"]

    def evaluate(variables):
        o = batched_apply(lambda b: apply_f(variables, b), {k: v for k, v in held.items() if k != "label"},
                          cfg.eval_batch)
        ef = frame_errors(o["hm"], caches["eval"].arrays)
        res = summarise_keypoints(ef, cover)
        res.update(summarise_keypoints(er_held, cover, "rgb_"))
        res.update(summarise_keypoints(ed_held, cover, "depth_"))
        res["accuracy"] = float(np.mean((o["score"] > 0.5) == (held["label"] > 0.5)))
        res["mean_score"] = float(np.mean(o["score"]))
        best = np.minimum(er_held["mpjpe_px"], ed_held["mpjpe_px"])
        res["oracle_mpjpe_px"] = float(np.mean(best))  # picking the better branch per example
        return res

    return Task(init=init, loss=loss, data=source, evaluate=evaluate, best_metric="mpjpe_px", describe="fusion")

