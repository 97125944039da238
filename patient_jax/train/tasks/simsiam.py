"""The SimSiam task: pretraining the depth backbone on unlabeled depth images.

    python experiments/pretrain_simsiam.py --config cpu --workdir out/runs/simsiam --set data_root=out/slp
    python experiments/pretrain_simsiam.py --config cpu --workdir DIR --set unlabeled_root=MORE --set num_frames=500
    python experiments/pretrain_simsiam.py --config cpu --workdir DIR --set source=frames --set data_root=DEPTH_FOLDER

`source="crops"` (the default): the depth crops of patients the detector trains on, cut by the
same crop function (`data.pipeline.CropCache`, the detector's padding and `crop_context`) from
the training split of `data_root` and of `unlabeled_root` (more renders; no label is read but
the box), `num_frames` of them (a seeded subset; 0: all). `source="frames"`: whole depth
frames (a `DepthFolder` of 16-bit PNG mm or .npy, or an SLP-layout tree's frames, resized to
`frame_size`). Two views of each from `data.augment.augment_depth` (a random resized crop of
`crop_scale_min`-1 of the area, mirrored with `flip_prob`, depth scale and offset, noise, blur, erasing, holes);
SGD with lr = base_lr x B / 256, momentum 0.9, weight decay 1e-4 (not on biases and norms) and a
cosine schedule. Logs the loss and `z_std`, the standard deviation of the l2-normalised
projections (about 1/sqrt(d) when healthy, 0 when collapsed). With an SLP-layout `data_root`,
every `eval_every` steps a k-NN probe (`train.probe`) of the backbone's features on the
validation crops (bank: the labelled training crops of `data_root`) logs `knn_mpjpe_px` and
`knn_pck03`; at the end `probe.json` sets it beside the raw input's and the random
initialisation's, with how far each backbone's features ignore a left-right mirror
(`flip_similarity`). Writes `backbone.npz` (the HRNet backbone's variables) for
`train_keypoints.py --set init=WORKDIR`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from data_synth.slp_layout import COVERS
from patient_jax import models as M
from patient_jax.data.augment import DepthAugConfig
from patient_jax.data.inputs import check_depth_input, network_depth, network_height
from patient_jax.data.pipeline import CropCache, DepthFrameSource, depth_crops, load_depth_frames
from patient_jax.train.probe import flip_similarity, grid_features, input_features, knn_keypoints, probe_summary
from patient_jax.train.config import TrainConfig
from patient_jax.train.loop import Task
from patient_jax.train.weights import save_variables

__all__ = ["SimSiamConfig", "get_config", "build_task", "ssl_crops", "probe_sets", "view_augmentation", "DESCRIPTION"]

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
    source: str = "crops"  # "crops": the detector's depth crops of patients; "frames": whole frames
    unlabeled_root: str = ""  # crops: another SLP-layout tree whose training split joins data_root's
    lab: str = "danaLab"
    covers: tuple = COVERS
    crop_context: float = 1.5  # crops: cached with this context around the nominal box (the detector's)
    # the views' depth scale and offset: the crops' heights are lifted by HEIGHT_SHIFT (2 m) before
    # augment_depth, so a scale s moves the table by 2 (s - 1) m; these keep it within the
    # detector's own augmentation (depth_offset 0.03, depth_scale 0.05) plus a few cm
    scale_range: tuple = (0.98, 1.02)
    offset_range: tuple = (-0.05, 0.05)
    # each view is mirrored with this probability, independently of the other: 0.5 teaches
    # invariance to a left-right mirror, which a keypoint detector must not have (RESULTS.md)
    flip_prob: float = 0.5
    probe_k: int = 10  # the k-NN probe's neighbours
    probe_grid: int = 4  # ... and its feature grid

    def __post_init__(self):
        super().__post_init__()
        if self.source not in ("crops", "frames"):
            raise ValueError(f"SimSiamConfig: source must be 'crops' or 'frames', got {self.source!r}")
        if self.arch not in M.HRNET_ARCHS:
            raise ValueError(f"SimSiamConfig: arch must be one of {sorted(M.HRNET_ARCHS)}, got {self.arch!r}")
        if self.input_size % 32:
            raise ValueError(f"SimSiamConfig: input_size must be a multiple of 32, got {self.input_size}")
        if self.crop_context < 1:
            raise ValueError(f"SimSiamConfig: crop_context must be >= 1, got {self.crop_context}")
        if self.num_frames < 0 or self.probe_k < 1 or self.probe_grid < 1:
            raise ValueError(f"SimSiamConfig: num_frames must be >= 0 and probe_k, probe_grid >= 1, got "
                             f"{self.num_frames}, {self.probe_k}, {self.probe_grid}")
        check_depth_input(self.depth_input, "SimSiamConfig")
        try:
            view_augmentation(self)
        except ValueError as e:
            raise ValueError(f"SimSiamConfig: the views' augmentation: {e}") from None


def view_augmentation(cfg: SimSiamConfig) -> DepthAugConfig:
    """The augmentation each of the two views draws independently (`data.augment.augment_depth`)."""
    return DepthAugConfig(out_size=(cfg.input_size, cfg.input_size), crop_scale=(cfg.crop_scale_min, 1.0),
                          flip_prob=cfg.flip_prob, scale_range=tuple(cfg.scale_range),
                          offset_range=tuple(cfg.offset_range))


def get_config(variant: str = "cpu") -> SimSiamConfig:
    if variant == "smoke":
        # views of at least half a crop: 80 steps on a tiny tree's 6 crops learn (at 0.2 they do not)
        c = SimSiamConfig(arch="micro", input_size=32, frame_size=(64, 53), steps=12, batch_size=4,
                          checkpoint_every=4, dim=64, pred_dim=16, probe_k=3, crop_scale_min=0.5)
    elif variant == "cpu":
        # W18-small on 64 x 64 views of the detector's crops (cached at 96 with 1.5 context): about
        # 36 examples/s on 2 cores. 1,500 steps: the loss starts to fall near step 300 (RESULTS.md)
        c = SimSiamConfig(input_size=64, steps=1500, batch_size=32, checkpoint_every=250, eval_every=250,
                          log_every=10, dim=512, pred_dim=128, warmup_steps=20)
    elif variant == "paper":
        c = SimSiamConfig(arch="w32", input_size=256, frame_size=(512, 424), steps=40_000, batch_size=256,
                          checkpoint_every=2000, log_every=50)
    else:
        raise ValueError(f"unknown config variant {variant!r}; choose smoke, cpu or paper")
    return dataclasses.replace(c, lr=c.base_lr * c.batch_size / 256)


def _context_size(cfg: SimSiamConfig) -> int:
    side = cfg.input_size * cfg.crop_context
    if abs(side - round(side)) > 1e-6 or (round(side) - cfg.input_size) % 2:
        raise ValueError(f"SimSiamConfig: input_size x crop_context ({cfg.input_size} x {cfg.crop_context}) must be a "
                         f"whole number of px with an even margin, so that the nominal crop is its centre")
    return int(round(side))


def ssl_crops(cfg: SimSiamConfig, cache_dir, progress: bool = True) -> tuple[np.ndarray, list]:
    """SimSiam's crops: `[N, C, C, 2]` (height above the table in metres and validity;
    `[N, C, C, 1]` depth for `depth_input="median"`), `C = input_size x crop_context`, from
    `CropCache` exactly as the detector cuts its training crops, over the training split of
    `data_root` and of `unlabeled_root`; `num_frames` of them when set (seeded). Also the
    caches (the first is `data_root`'s, the k-NN probe's bank)."""
    size = _context_size(cfg)
    roots = [cfg.data_root] + ([cfg.unlabeled_root] if cfg.unlabeled_root else [])
    caches = [CropCache(r, split="train", lab=cfg.lab, covers=tuple(cfg.covers), size=size, context=cfg.crop_context,
                        cache_dir=cache_dir, progress=progress) for r in roots]
    crops = np.concatenate([depth_crops(c, cfg.depth_input) for c in caches])
    if cfg.num_frames:
        if cfg.num_frames > len(crops):
            raise ValueError(f"SimSiam: num_frames={cfg.num_frames} but {' and '.join(roots)} hold {len(crops)} training "
                             f"crops; render more (patient-jax synth-slp) or lower num_frames")
        keep = np.sort(np.asarray(jax.random.permutation(jax.random.PRNGKey(cfg.seed), len(crops)))[:cfg.num_frames])
        crops = crops[keep]
    return crops, caches


def _network_input(crops: np.ndarray, depth_input: str) -> np.ndarray:
    if depth_input == "table":
        return np.asarray(network_height(crops[..., :1], crops[..., 1:]))
    return np.asarray(network_depth(crops))


def probe_sets(cfg: SimSiamConfig, bank_cache: CropCache, cache_dir, progress: bool = True) -> dict:
    """The k-NN probe's data: the bank (the centres of `bank_cache`'s context crops, i.e. the
    nominal training crops, and their joints in crop px) and the queries (the validation
    split's crops, cut as the detector's evaluation cuts them); network inputs `[*, S, S, C]`."""
    size = cfg.input_size
    m = (bank_cache.size - size) // 2
    a = bank_cache.arrays
    bank = _network_input(depth_crops(bank_cache, cfg.depth_input)[:, m:m + size, m:m + size], cfg.depth_input)
    val = CropCache(cfg.data_root, split="val", lab=cfg.lab, covers=tuple(cfg.covers), size=size,
                    cache_dir=cache_dir, progress=progress)
    return {"bank": bank, "bank_joints": a["joints"] - m, "query": _network_input(depth_crops(val, cfg.depth_input),
                                                                                   cfg.depth_input),
            "val": val.arrays}


def build_task(cfg: SimSiamConfig, workdir) -> Task:
    aug = view_augmentation(cfg)
    cache_dir = Path(workdir) / "data_cache"
    probe = None
    if cfg.source == "crops":
        frames, caches = ssl_crops(cfg, cache_dir)
        probe = probe_sets(cfg, caches[0], cache_dir)
        print(f"simsiam: {len(frames)} depth crops of {frames.shape[1]} px (context {cfg.crop_context}); the probe: "
              f"{len(probe['bank'])} training crops, {len(probe['query'])} validation crops", file=sys.stderr)
    else:
        if cfg.unlabeled_root:
            raise ValueError("SimSiam: unlabeled_root is for source='crops'; with frames, point data_root at the folder")
        frames = load_depth_frames(cfg.data_root, cfg.num_frames or None, tuple(cfg.frame_size), seed=cfg.seed,
                                   depth_input=cfg.depth_input)
    source = DepthFrameSource(frames, cfg.batch_size, aug, seed=cfg.seed, depth_input=cfg.depth_input)
    backbone = M.hrnet(cfg.arch, num_joints=0)
    model = M.SimSiam(backbone, dim=cfg.dim, pred_dim=cfg.pred_dim)

    def init(key, batch):
        return model.init(key, batch["view1"][:2], batch["view2"][:2])

    def loss(params, bs, batch, key):
        (out, _), upd = model.apply({"params": params, "batch_stats": bs}, batch["view1"], batch["view2"],
                                    train=True, mutable=["batch_stats"])
        l = M.simsiam_loss(**out)
        z = out["z1"] / jnp.linalg.norm(out["z1"], axis=-1, keepdims=True)
        z_std = jnp.mean(jnp.std(jax.lax.stop_gradient(z), axis=0))
        return l, {"simsiam": l, "z_std": z_std, "z_std_healthy": jnp.asarray(1.0 / cfg.dim ** 0.5)}, upd["batch_stats"]

    def knn(bb_variables, feats=None):
        if feats is None:
            feats = [grid_features(backbone, bb_variables, probe[k], cfg.probe_grid) for k in ("bank", "query")]
        xy = knn_keypoints(feats[0], probe["bank_joints"], feats[1], probe["val"]["box"], cfg.input_size, cfg.probe_k)
        return probe_summary(xy, probe["val"])

    def backbone_variables(variables):
        return {c: v["backbone"] for c, v in variables.items() if "backbone" in v}

    def evaluate(variables):
        s = knn(backbone_variables(variables))
        return {"knn_mpjpe_px": s["mpjpe_px"]["all"], "knn_pck03": s["pck03"]["all"],
                **{f"knn_mpjpe_px/{c}": v for c, v in s["mpjpe_px"].items() if c != "all"}}

    def on_end(state, wd):
        variables = jax.device_get(state.variables)
        path = save_variables(Path(wd) / "backbone.npz", variables, prefix="backbone/")
        print(f"simsiam: wrote the backbone to {path}", file=sys.stderr)
        if probe is None:
            return
        rand = backbone.init(jax.random.PRNGKey(cfg.seed), probe["bank"][:1])
        res = {"k": cfg.probe_k, "grid": cfg.probe_grid, "bank_crops": int(len(probe["bank"])),
               "validation_crops": int(len(probe["query"])), "pretrain_crops": int(source.n), "steps": cfg.steps,
               "backbone": knn(backbone_variables(variables)), "random_init": knn(rand),
               "input": knn(None, [input_features(probe[k], cfg.probe_grid) for k in ("bank", "query")])}
        q = probe["query"]
        for name, v in (("backbone", backbone_variables(variables)), ("random_init", rand)):
            res[name]["flip_similarity"] = flip_similarity(
                *[grid_features(backbone, v, x, cfg.probe_grid) for x in (q, q[:, :, ::-1])])
        (Path(wd) / "probe.json").write_text(json.dumps(res, indent=2))
        print("simsiam: k-NN probe on the validation crops, MPJPE px: "
              + ", ".join(f"{k} {res[k]['mpjpe_px']['all']:.2f}" for k in ("backbone", "random_init", "input")),
              file=sys.stderr)

    return Task(init=init, loss=loss, data=source, evaluate=evaluate if probe is not None else None, on_end=on_end,
                describe="simsiam")
