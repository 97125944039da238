"""`predict(params, rgbd)`: keypoints, the fusion score and a metric SMPL mesh from one RGB-D frame.

Letters: B batch, H x W the depth frame (SLP: 512 x 424), K = 14 keypoints (SLP / LSP
order), J = 24 SMPL joints, V mesh vertices, S input crop side, h heatmap side.

    params = patient_jax.load_pretrained()                 # the shipped synthetic-small weights
    pred = patient_jax.predict(params, rgbd)               # rgbd [H, W, 4] or [B, H, W, 4]
    pred.keypoints, pred.score, pred.vertices              # [B, 14, 2] px, [B], [B, V, 3] metres

The whole of `predict` after the input checks is one jitted function of
`(params, rgbd, intrinsics)`: one compile per input shape (and per config, which is
static inside `params`). Its steps:
1. **Finding the patient** (no box is given): the mattress plane is fitted to the depth
   frame (inverse depth linear in pixels, refitted on what is not above it), and the
   patient is what stands more than `fg_height` above it; the box is the square around
   the foreground's robust extent. A frame with (almost) no foreground gives a box at the
   frame centre and a `presence` near 0, which scales the keypoint confidence.
2. **Both detectors** on that crop (RGB bilinear, depth nearest, normalised as in
   training), the attentive fusion score `s = P(RGB more reliable)`, the fused heatmaps
   `s * hm_rgb + (1 - s) * hm_depth`, DARK decoding. With `passes = 2`, a second pass
   on the crop the training data used (1.2 x the keypoints' box, centred) refines them.
3. **The mesh regressor** on clean Gaussian heatmaps of the fused keypoints (the
   synthetic pairs' crop), SMPL in the depth camera's axes.
4. **Placing the mesh** (`transl`, smplx semantics: `vertices = forward(body, betas, pose,
   transl)`): the depth under the visible torso keypoints (shoulders, hips) gives the body's
   surface there; the mesh's own surface above each of those joints is matched to it along
   the camera ray. Without usable depth there, the regressor's weak-perspective scale gives
   the distance.

Parameters, bundles: `PredictParams` holds the four networks' variables, the body model
and the static `PredictConfig`. `save_bundle` / `load_bundle` write and read it as one
`.npz` (float16 weights by default; no pickle, `allow_pickle=False`); `bundle_runs` makes
one from the training scripts' run folders; `load_pretrained` reads the shipped one by
name or any bundle by path.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from patient_jax import models as M
from patient_jax.input_pipeline import network_depth, network_rgb
from patient_jax.xla import jit

__all__ = ["PredictConfig", "PredictParams", "Prediction", "predict", "load_pretrained", "load_bundle",
           "save_bundle", "bundle_runs", "init_params", "find_patient", "crop_frames", "SLP_DEPTH_K", "PRETRAINED",
           "TORSO", "mattress_plane", "plane_in_camera", "keypoint_box"]

# SLP's depth camera (REFERENCE.md): f = 367.8 px, principal point (208.1, 259.7)
SLP_DEPTH_K = np.array([[367.8, 0.0, 208.1], [0.0, 367.8, 259.7], [0.0, 0.0, 1.0]], np.float32)
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
PRETRAINED = {"synthetic-small": PRETRAINED_DIR / "synthetic-small.npz"}
TORSO = (2, 3, 8, 9)  # R_Hip, L_Hip, R_Shoulder, L_Shoulder (LSP order)
BUNDLE_FORMAT = "patient-jax-bundle-1"


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """The static part of a `PredictParams`: architectures, sizes and the patient finder."""

    input_size: int = 96  # the detectors' square input crop
    rgb_arch: str = "w18_small"
    depth_arch: str = "w18_small"
    head: str = "softmax"  # the detectors' HRNet head ("linear" or "softmax")
    fusion_dim: int = 128
    fusion_heads: int = 4
    fusion_grid: int = 8
    fusion_hidden: int = 128
    regressor_arch: str = "small"  # "resnet18", "small" or "tiny" (train_regressor.py's arch)
    regressor_heatmap_size: int = 64
    regressor_sigma: float = 2.0  # the regressor's input Gaussians (heatmap px)
    regressor_padding: float = 1.2  # the pairs' crop: padding x the keypoints' longest side
    crop_padding: float = 1.2  # the detectors' crop (CropCache's padding)
    passes: int = 2  # 1: the foreground box only; 2: refine on the keypoints' box
    body_model: str = "open"  # what `load_bundle` loads when no body model is given
    fg_height: float = 0.06  # metres above the mattress plane that count as the patient
    fg_box_scale: float = 1.1  # box side = this x the foreground's longest extent
    fg_min_fraction: float = 0.01  # foreground below this fraction of the frame: nobody there
    plane_stride: int = 4  # pixel stride of the plane fit's grid
    depth_window: int = 7  # px: the median window of the depth under a torso keypoint

    def __post_init__(self):
        if self.input_size % 32:
            raise ValueError(f"PredictConfig: input_size must be a multiple of 32, got {self.input_size}")
        if self.passes not in (1, 2):
            raise ValueError(f"PredictConfig: passes must be 1 or 2, got {self.passes}")
        if self.head not in ("linear", "softmax"):
            raise ValueError(f"PredictConfig: head must be 'linear' or 'softmax', got {self.head!r}")
        if self.regressor_arch not in ("resnet18", "small", "tiny"):
            raise ValueError(f"PredictConfig: regressor_arch must be resnet18, small or tiny, got "
                             f"{self.regressor_arch!r}")


@flax.struct.dataclass
class PredictParams:
    """Everything `predict` needs: `rgb`, `depth`, `fusion`, `regressor` (Flax variables),
    `body` (an `smpl.BodyModel`), and the static `config`."""

    rgb: Any
    depth: Any
    fusion: Any
    regressor: Any
    body: smpl.BodyModel
    config: PredictConfig = flax.struct.field(pytree_node=False, default=PredictConfig())


@flax.struct.dataclass
class Prediction:
    """`predict`'s output; px in the input frame, metres in the depth camera's frame.

    keypoints [B, K, 2] fused (DARK), confidence [B, K] in [0, 1], keypoints_rgb and
    keypoints_depth [B, K, 2] (each branch alone, on the same crop), score [B]
    (P(RGB is more reliable)), box [B, 3] (x0, y0, side: the detectors' last crop),
    presence [B] (the foreground's share of `fg_min_fraction`, clipped to 1), pose [B, J, 3]
    (axis-angle; the root in the camera's axes), betas [B, 10], transl [B, 3],
    vertices [B, V, 3], joints3d [B, J, 3], keypoints3d [B, K, 3]."""

    keypoints: jax.Array
    confidence: jax.Array
    keypoints_rgb: jax.Array
    keypoints_depth: jax.Array
    score: jax.Array
    box: jax.Array
    presence: jax.Array
    pose: jax.Array
    betas: jax.Array
    transl: jax.Array
    vertices: jax.Array
    joints3d: jax.Array
    keypoints3d: jax.Array


# --------------------------------------------------------------------------- the networks


def _networks(cfg: PredictConfig):
    rgb = M.hrnet(cfg.rgb_arch, num_joints=14, head=cfg.head)
    depth = M.hrnet(cfg.depth_arch, num_joints=14, head=cfg.head)
    fusion = M.AttentiveFusion(dim=cfg.fusion_dim, heads=cfg.fusion_heads, grid=cfg.fusion_grid,
                               hidden=cfg.fusion_hidden)
    reg = {"tiny": M.MeshRegressorTiny, "small": M.MeshRegressorSmall, "resnet18": M.MeshRegressor}[
        cfg.regressor_arch]()
    return rgb, depth, fusion, reg


def _fill(shapes, seed: int):
    """Values for a tree of shapes: BatchNorm scales and variances 1, biases and means 0,
    other weights N(0, 1 / fan_in) (LeCun normal)."""
    rng = np.random.default_rng(seed)

    def one(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        if name in ("scale", "var"):
            return jnp.ones(leaf.shape, leaf.dtype)
        if name in ("bias", "mean") or len(leaf.shape) < 2:
            return jnp.zeros(leaf.shape, leaf.dtype)
        fan_in = int(np.prod(leaf.shape[:-1]))
        return jnp.asarray(rng.normal(0, 1 / np.sqrt(fan_in), leaf.shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(one, shapes)


def _shapes(config: PredictConfig, dtype=jnp.float32):
    """The four networks' variables as shapes (`jax.ShapeDtypeStruct` trees)."""
    rgb, depth, fusion, reg = _networks(config)
    S, h = config.input_size, config.regressor_heatmap_size
    key = jax.random.PRNGKey(0)
    rgb_x, dep_x = jnp.zeros((1, S, S, 3), dtype), jnp.zeros((1, S, S, 1), dtype)
    s_rgb = jax.eval_shape(rgb.init, key, rgb_x)
    s_dep = jax.eval_shape(depth.init, key, dep_x)
    hm, aux = jax.eval_shape(rgb.apply, s_rgb, rgb_x)
    f = jax.ShapeDtypeStruct(aux["features"].shape, dtype)
    s_fus = jax.eval_shape(fusion.init, key, f, f, hm, hm)
    s_reg = jax.eval_shape(reg.init, key, jnp.zeros((1, h, h, 14), dtype))
    return s_rgb, s_dep, s_fus, s_reg


def init_params(key: jax.Array, config: PredictConfig = PredictConfig(), body: smpl.BodyModel | None = None,
                dtype=jnp.float32) -> PredictParams:
    """Freshly initialised `PredictParams` of `config` (for benchmarks and tests; untrained)."""
    body = smpl.load(config.body_model) if body is None else body
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    v_rgb, v_dep, v_fus, v_reg = (_fill(t, seed + i) for i, t in enumerate(_shapes(config, dtype)))
    return PredictParams(rgb=v_rgb, depth=v_dep, fusion=v_fus, regressor=v_reg, body=body, config=config)


# --------------------------------------------------------------------------- the patient


def _fit_plane(u, v, w_inv_z, w):
    """Weighted least squares `1/z = a u + b v + c` -> (a, b, c)."""
    A = jnp.stack([u, v, jnp.ones_like(u)], -1)
    Aw = A * w[:, None]
    M_ = A.T @ Aw + 1e-6 * jnp.eye(3)
    return jnp.linalg.solve(M_, Aw.T @ w_inv_z)


def mattress_plane(depth: ArrayLike, cfg: PredictConfig = PredictConfig()) -> jax.Array:
    """`depth [H, W]` metres (0 = missing) -> `coef [3]`: the mattress plane as inverse depth
    linear in the pixel coordinates, `1 / z = a u / W + b v / H + c` (`find_patient`'s fit;
    `plane_in_camera` turns it into a plane in the camera's frame)."""
    d = jnp.asarray(depth, jnp.float32)
    H, W = d.shape
    st = cfg.plane_stride
    g = d[::st, ::st]
    vv, uu = jnp.meshgrid(jnp.arange(0, H, st, dtype=jnp.float32), jnp.arange(0, W, st, dtype=jnp.float32),
                          indexing="ij")
    z, u, v = g.reshape(-1), uu.reshape(-1) / W, vv.reshape(-1) / H
    valid = z > 0
    zq = jnp.where(valid, z, jnp.inf)
    near = jnp.sort(zq)[jnp.maximum(0, (jnp.sum(valid) // 100) - 1)]  # the 1st percentile: the nearest surface
    support = valid & (z < near + 0.55)
    inv = jnp.where(valid, 1.0 / jnp.where(valid, z, 1.0), 0.0)
    coef = _fit_plane(u, v, inv, support.astype(jnp.float32))
    for _ in range(6):
        zp = 1.0 / jnp.maximum(coef[0] * u + coef[1] * v + coef[2], 1e-3)
        # drop what stands above the fit (the patient, the pillow); keep what lies below it, so
        # that a first fit lifted by a large patient still sinks onto the mattress
        w = (support & (z > zp - 0.02) & (z < zp + 0.3)).astype(jnp.float32)
        coef = _fit_plane(u, v, inv, w)
    return coef


def plane_in_camera(coef: ArrayLike, K: ArrayLike, shape: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """`mattress_plane`'s `coef [3]`, the intrinsics `K [3, 3]` and the frame's `(H, W)` ->
    `(normal [3], offset [])` in the camera's frame: `height(P) = normal . P + offset` is a
    point's distance above the plane, towards the camera (the unit normal points at it).

    With `u = fx X / Z + cx` (and v alike), `1 / Z = a u / W + b v / H + c` is `m . P = 1`
    for `m = (a fx / W, b fy / H, a cx / W + b cy / H + c)`, so `height = (1 - m . P) / |m|`."""
    a, b, c = jnp.asarray(coef, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    H, W = shape
    m = jnp.stack([a * K[0, 0] / W, b * K[1, 1] / H, a * K[0, 2] / W + b * K[1, 2] / H + c])
    n = jnp.linalg.norm(m)
    return -m / n, 1.0 / n


def find_patient(depth: ArrayLike, cfg: PredictConfig = PredictConfig()) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`depth [H, W]` metres (0 = missing) -> `(box [3], presence [], height [H, W])`.

    The mattress plane (`mattress_plane`): on a grid of every `plane_stride`-th pixel, inverse
    depth is fitted linearly in the pixel coordinates (a plane in the camera's frame), first on
    the pixels within 0.55 m of the nearest surface (the patient, the bed; not the floor 0.75 m
    below the mattress), then six times on those not more than 2 cm above, nor 30 cm below,
    the last fit: the patient always lies above the plane, so the fit sinks onto the mattress.
    `height` is the plane's depth minus the frame's (metres above it, 0 where missing); the
    foreground (height > `fg_height`) gives the box: the 1st-99th percentile extent in x
    and y, `fg_box_scale` x its longer side, centred."""
    d = jnp.asarray(depth, jnp.float32)
    H, W = d.shape
    coef = mattress_plane(d, cfg)
    Y, X = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    zp = 1.0 / jnp.maximum(coef[0] * X / W + coef[1] * Y / H + coef[2], 1e-3)
    height = jnp.where(d > 0, zp - d, 0.0)
    fg = (height > cfg.fg_height) & (height < 1.0)
    n = jnp.sum(fg)
    presence = jnp.clip(n / (cfg.fg_min_fraction * H * W), 0.0, 1.0)

    def extent(coord):
        c = jnp.sort(jnp.where(fg, coord, jnp.inf).reshape(-1))
        lo = c[jnp.clip(n // 100, 0, H * W - 1)]
        hi = c[jnp.clip(n - 1 - n // 100, 0, H * W - 1)]
        return lo, hi

    x_lo, x_hi = extent(X)
    y_lo, y_hi = extent(Y)
    ok = n >= 16
    cx = jnp.where(ok, (x_lo + x_hi) / 2, (W - 1) / 2)
    cy = jnp.where(ok, (y_lo + y_hi) / 2, (H - 1) / 2)
    side = jnp.where(ok, cfg.fg_box_scale * jnp.maximum(x_hi - x_lo, y_hi - y_lo) + 1.0, float(max(H, W)))
    side = jnp.maximum(side, 32.0)
    # box corner in the crops' convention: centre c = x0 + side / 2 - 0.5
    box = jnp.stack([cx + 0.5 - side / 2, cy + 0.5 - side / 2, side])
    return box, presence, height


def keypoint_box(keypoints: jax.Array, padding: float) -> jax.Array:
    """`[..., K, 2]` -> the crops' box `[..., 3]` = (x0, y0, side): `padding` x the longest side
    of the keypoints' box, centred (`datasets.crop_example`)."""
    lo, hi = keypoints.min(-2), keypoints.max(-2)
    side = jnp.maximum(padding * jnp.max(hi - lo, -1), 16.0)
    c = (lo + hi) / 2
    return jnp.concatenate([c - side[..., None] / 2, side[..., None]], -1)


def crop_frames(image: ArrayLike, box: ArrayLike, size: int, order: int) -> jax.Array:
    """`image [H, W, C]`, `box [3]` -> `[size, size, C]`: the crops' convention (crop px
    `p = (x - x0) * size / side - 0.5`), `order` 1 bilinear or 0 nearest, 0 outside."""
    img = jnp.asarray(image)
    box = jnp.asarray(box, jnp.float32)
    p = jnp.arange(size, dtype=jnp.float32)
    s = box[2] / size
    xs = (p + 0.5) * s + box[0]
    ys = (p + 0.5) * s + box[1]
    Y, X = jnp.meshgrid(ys, xs, indexing="ij")
    chans = [jax.scipy.ndimage.map_coordinates(img[..., c], [Y, X], order=order, mode="constant", cval=0.0)
             for c in range(img.shape[-1])]
    return jnp.stack(chans, -1)


# --------------------------------------------------------------------------- one frame


def _window_depth(depth, xy, r):
    """The median of the valid depth in a (2r+1)^2 window at each `xy [N, 2]`; 0 where none."""
    H, W = depth.shape
    off = jnp.arange(-r, r + 1)
    ix = jnp.clip(jnp.round(xy[:, 0]).astype(jnp.int32)[:, None, None] + off[None, None, :], 0, W - 1)
    iy = jnp.clip(jnp.round(xy[:, 1]).astype(jnp.int32)[:, None, None] + off[None, :, None], 0, H - 1)
    inside = ((xy[:, 0] >= 0) & (xy[:, 0] <= W - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= H - 1))
    vals = depth[iy, ix].reshape(xy.shape[0], -1)
    vals = jnp.where(vals > 0, vals, jnp.nan)
    med = jnp.nanmedian(vals, axis=-1)
    return jnp.where(inside & jnp.isfinite(med), med, 0.0)


def _detect(params: PredictParams, nets, rgb01, depth, box):
    cfg = params.config
    S = cfg.input_size
    net_rgb, net_depth, fusion, _ = nets
    c_rgb = crop_frames(rgb01, box, S, 1)
    c_dep = crop_frames(depth[..., None], box, S, 0)
    hm_r, aux_r = net_rgb.apply(params.rgb, network_rgb(c_rgb)[None])
    hm_d, aux_d = net_depth.apply(params.depth, network_depth(c_dep[None]))
    fused, aux_f = fusion.apply(params.fusion, aux_r["features"], aux_d["features"], hm_r, hm_d)
    h = hm_r.shape[1]

    def decode(hm):
        xy, _ = M.decode_heatmaps(hm[0], "dark")
        return M.heatmap_to_image(xy, box, h)

    # confidence: the heatmap's share of its mass in the 3 x 3 px around its peak
    p = fused[0] / jnp.maximum(jnp.sum(fused[0], axis=(0, 1), keepdims=True), 1e-9)
    win = jax.lax.reduce_window(p, 0.0, jax.lax.add, (3, 3, 1), (1, 1, 1), "SAME")
    conf = jnp.max(win, axis=(0, 1))
    return {"keypoints": decode(fused), "rgb": decode(hm_r), "depth": decode(hm_d), "score": aux_f["score"][0],
            "confidence": conf}


def _regressor_input(kp, cfg: PredictConfig):
    h = cfg.regressor_heatmap_size
    box = keypoint_box(kp, cfg.regressor_padding)
    k2 = (kp - box[None, :2]) * (h / box[2]) - 0.5
    inside = jnp.all((k2 >= -0.5) & (k2 < h - 0.5), -1).astype(jnp.float32)
    from data_synth.pairs import draw_heatmaps

    return draw_heatmaps(k2, inside, h, cfg.regressor_sigma), box


def _place(params: PredictParams, kp, depth, K, verts, kp3d, cam, reg_box):
    """`transl [3]` for the root-relative mesh (`verts [V, 3]`, `kp3d [K, 3]`) in camera axes."""
    cfg = params.config
    Kinv = jnp.linalg.inv(K)
    t_idx = jnp.asarray(TORSO)
    uv = kp[t_idx]
    dz = _window_depth(depth, uv, cfg.depth_window // 2)  # [4] the surface under each torso keypoint
    rays = (Kinv @ jnp.concatenate([uv, jnp.ones((len(TORSO), 1))], -1).T).T  # [4, 3], z = 1
    J = kp3d[t_idx]  # [4, 3]
    # the mesh's own surface over each torso joint: its nearest vertex (smallest z) within 6 cm in x, y
    dxy = jnp.linalg.norm(verts[None, :, :2] - J[:, None, :2], axis=-1)  # [4, V]
    near = dxy < 0.06
    surf = jnp.min(jnp.where(near, verts[None, :, 2], jnp.inf), axis=-1)
    offset = jnp.where(jnp.isfinite(surf), surf - J[:, 2], 0.0)  # <= 0: the surface is nearer than the joint
    ok = dz > 0
    # the joints' z fixed by the depth; x, y by their rays at that depth
    zj = dz - offset
    t_k = rays * zj[:, None] - J
    w = ok.astype(jnp.float32)
    t_depth = jnp.sum(t_k * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    # without depth: the weak-perspective scale (s maps the pairs' crop to [-1, 1])
    f = K[0, 0]
    tz = 2.0 * f / (jnp.maximum(cam[0], 1e-3) * reg_box[2])
    c = jnp.mean(uv, 0)
    t_weak = (Kinv @ jnp.array([c[0], c[1], 1.0])) * (tz + jnp.mean(J[:, 2])) - jnp.mean(J, 0)
    return jnp.where(jnp.sum(w) > 0, t_depth, t_weak)


def _predict_one(params: PredictParams, rgbd, K):
    cfg = params.config
    nets = _networks(cfg)
    rgb01, depth = rgbd[..., :3], rgbd[..., 3]
    box0, presence, _ = find_patient(depth, cfg)

    def one_pass(_, carry):  # a loop, so that the detectors are compiled once for both passes
        box, _, _ = carry
        det = _detect(params, nets, rgb01, depth, box)
        return keypoint_box(det["keypoints"], cfg.crop_padding), det, box

    det0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: _detect(params, nets, rgb01, depth, box0)))
    _, det, box = jax.lax.fori_loop(0, cfg.passes, one_pass, (box0, det0, box0))
    kp = det["keypoints"]
    hm, reg_box = _regressor_input(kp, cfg)
    out, _ = nets[3].apply(params.regressor, hm[None])
    body = params.body
    o = smpl.forward(body, out["betas"], out["rotmat"])
    root = o.joints[0, 0]
    verts, joints = o.vertices[0] - root, o.joints[0] - root
    kp3d = smpl.keypoints(body, o)[0] - root
    t = _place(params, kp, depth, K, verts, kp3d, out["cam"][0], reg_box)
    # smplx semantics: forward(body, betas, pose, transl) puts the root joint at root + transl
    return {"keypoints": kp, "confidence": det["confidence"] * presence, "keypoints_rgb": det["rgb"],
            "keypoints_depth": det["depth"], "score": det["score"], "box": box, "presence": presence,
            "pose": out["pose"][0].reshape(-1, 3), "betas": out["betas"][0], "transl": t - root,
            "vertices": verts + t, "joints3d": joints + t, "keypoints3d": kp3d + t}


TRACES = {"predict": 0}  # how often the jitted predict was traced (a test counts recompiles)


def _predict_impl(params: PredictParams, rgbd: jax.Array, K: jax.Array) -> Prediction:
    TRACES["predict"] += 1
    return Prediction(**jax.vmap(_predict_one, in_axes=(None, 0, 0))(params, rgbd, K))


# the project's CPU compiler options (patient_jax.xla): faster to compile and to run
_predict_batch = jit(_predict_impl)


# --------------------------------------------------------------------------- the public call


def _check_input(rgbd, intrinsics):
    x = np.asarray(rgbd) if not isinstance(rgbd, jax.Array) else rgbd
    if x.ndim not in (3, 4):
        raise ValueError(f"predict: expected rgbd [H, W, 4] or [B, H, W, 4], got shape {tuple(x.shape)}")
    if x.shape[-1] != 4:
        raise ValueError(f"predict: expected 4 channels (RGB registered to the depth frame, then depth in "
                         f"metres), got {x.shape[-1]} in shape {tuple(x.shape)}")
    batched = x.ndim == 4
    if not batched:
        x = x[None]
    if min(x.shape[1:3]) < 32:
        raise ValueError(f"predict: the frame must be at least 32 x 32 px, got {tuple(x.shape[1:3])}")
    if x.dtype == np.uint8:
        raise ValueError("predict: a uint8 rgbd array cannot hold depth in metres; pass float32 with RGB "
                         "as uint8 values (0-255) or floats in [0, 1]")
    x = jnp.asarray(x, jnp.float32)
    depth = np.asarray(x[..., 3])
    if not np.all(np.isfinite(depth)):
        raise ValueError("predict: depth (channel 3) has non-finite values; mark missing depth with 0")
    if np.any(depth < 0):
        raise ValueError(f"predict: depth (channel 3) must be metres >= 0 (0 = missing), got a minimum of "
                         f"{depth.min():.3g}")
    empty = [i for i in range(len(depth)) if not np.any(depth[i] > 0)]
    if empty:
        raise ValueError(f"predict: all depth is missing (0) in frame(s) {empty}")
    rgb = np.asarray(x[..., :3])
    if not np.all(np.isfinite(rgb)):
        raise ValueError("predict: RGB (channels 0-2) has non-finite values")
    if rgb.min() < 0 or rgb.max() > 255:
        raise ValueError(f"predict: RGB must be in [0, 1] (floats) or [0, 255] (uint8 values), got "
                         f"[{rgb.min():.3g}, {rgb.max():.3g}]")
    if rgb.max() > 1.0:  # uint8 values in a float array
        x = x.at[..., :3].divide(255.0)
    B = x.shape[0]
    K = SLP_DEPTH_K if intrinsics is None else np.asarray(intrinsics, np.float32)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"predict: intrinsics must be [3, 3] or [B, 3, 3] with B = {B}, got {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise ValueError("predict: intrinsics must be finite with positive focal lengths")
    return x, jnp.asarray(K), batched


def predict(params: PredictParams, rgbd: ArrayLike, intrinsics: ArrayLike | None = None) -> Prediction:
    """Keypoints, the fusion score and a metric mesh from RGB-D frames.

    `rgbd [H, W, 4]` or `[B, H, W, 4]`: channels 0-2 RGB registered to the depth frame
    (floats in [0, 1], or 0-255 values, which are scaled), channel 3 depth in metres
    (0 = missing); what `SLPDataset` gives, stacked. `intrinsics [3, 3]` or `[B, 3, 3]`:
    the depth camera's K (default SLP's, `SLP_DEPTH_K`). Returns a `Prediction` with a
    leading batch axis (kept for batched input, dropped for one frame)."""
    if not isinstance(params, PredictParams):
        raise ValueError(f"predict: params must be a PredictParams (load_pretrained / load_bundle), got "
                         f"{type(params).__name__}")
    x, K, batched = _check_input(rgbd, intrinsics)
    out = _predict_batch(params, x, K)
    return out if batched else jax.tree.map(lambda a: a[0], out)


# --------------------------------------------------------------------------- bundles

_PARTS = ("rgb", "depth", "fusion", "regressor")


def save_bundle(params: PredictParams, path, dtype: str = "float16", meta: dict | None = None) -> Path:
    """Write `params` (without the body model, named by `config.body_model`) as one `.npz`:
    `"<part>/<collection>/<module>/.../<leaf>"` for the four networks, floating arrays in
    `dtype` ("float16" or "float32"), the config (and `meta`) as JSON text."""
    from patient_jax.models.transfer import flatten_variables

    if dtype not in ("float16", "float32"):
        raise ValueError(f"save_bundle: dtype must be 'float16' or 'float32', got {dtype!r}")
    flat = {}
    for part in _PARTS:
        for (col, name), leaf in flatten_variables(getattr(params, part)).items():
            a = np.asarray(leaf)
            flat[f"{part}/{col}/{name}"] = a.astype(dtype) if np.issubdtype(a.dtype, np.floating) else a
    flat["__format__"] = np.array(BUNDLE_FORMAT)
    flat["__config__"] = np.array(json.dumps(dataclasses.asdict(params.config)))
    flat["__meta__"] = np.array(json.dumps(meta or {}))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **flat)
    tmp.rename(path)
    return path


def _nest(flat: dict) -> dict:
    out: dict = {}
    for k, v in flat.items():
        d = out
        parts = k.split("/")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


_BUNDLES: dict = {}  # (path, mtime, size, body) -> PredictParams: params are immutable, reading costs seconds


def load_bundle(path, body: smpl.BodyModel | None = None) -> PredictParams:
    """A `save_bundle` file -> `PredictParams` (float32). `body`: the body model to use
    (default: `smpl.load(config.body_model)`, the open model for the shipped weights).
    Every array is checked against the config's networks: a missing, extra or misshapen
    entry is a ValueError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bundle not found: {path} (make one with `patient-jax bundle`)")
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size, None if body is None else id(body))
    if key not in _BUNDLES:
        if len(_BUNDLES) > 4:
            _BUNDLES.clear()
        _BUNDLES[key] = _read_bundle(path, body)
    return _BUNDLES[key]


def _read_bundle(path: Path, body) -> PredictParams:
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise ValueError(f"cannot read bundle {path}: {type(e).__name__}: {e}") from None
    if str(flat.pop("__format__", "")) != BUNDLE_FORMAT:
        raise ValueError(f"{path} is not a patient-jax bundle (no {BUNDLE_FORMAT!r} marker)")
    try:
        raw = json.loads(str(flat.pop("__config__")))
        flat.pop("__meta__", None)
        known = {f.name for f in dataclasses.fields(PredictConfig)}
        cfg = PredictConfig(**{k: v for k, v in raw.items() if k in known})
    except (KeyError, TypeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path}: bad or missing config: {e}") from None
    body = smpl.load(cfg.body_model) if body is None else body
    ref = dict(zip(_PARTS, _shapes(cfg)))
    parts = {}
    from patient_jax.models.transfer import flatten_variables

    for part in _PARTS:
        want = {f"{part}/{c}/{n}": leaf for (c, n), leaf in flatten_variables(ref[part]).items()}
        have = {k: v for k, v in flat.items() if k.startswith(part + "/")}
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        if missing or extra:
            raise ValueError(f"{path}: the {part} weights do not match the config's network "
                             f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                             f"unexpected {extra[:3]}{'...' if len(extra) > 3 else ''})")
        for k, leaf in want.items():
            if have[k].shape != leaf.shape:
                raise ValueError(f"{path}: {k} has shape {have[k].shape}, the config's network needs {leaf.shape}")
            if not np.all(np.isfinite(have[k])):
                raise ValueError(f"{path}: {k} has non-finite values")
        parts[part] = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32),
                                   _nest({k[len(part) + 1:]: v for k, v in have.items()}))
    return PredictParams(**parts, body=body, config=cfg)


def load_pretrained(name_or_path: str | Path = "synthetic-small", body: smpl.BodyModel | None = None) -> PredictParams:
    """The shipped weights by name (`PRETRAINED`: "synthetic-small", trained on synthetic
    SLP scenes only, see `patient_jax/pretrained/MODEL_CARD.md`), or any `save_bundle` /
    `patient-jax bundle` file by path."""
    key = str(name_or_path)
    if key in PRETRAINED:
        if not PRETRAINED[key].is_file():
            raise FileNotFoundError(f"the shipped weights {key!r} are missing from the package ({PRETRAINED[key]})")
        return load_bundle(PRETRAINED[key], body)
    p = Path(name_or_path)
    if not p.exists():
        raise FileNotFoundError(f"no weights named {key!r}: choose one of {sorted(PRETRAINED)} or give a bundle "
                                f"path (patient-jax bundle makes one from training runs)")
    return load_bundle(p, body)


def bundle_runs(rgb_run, depth_run, fusion_run, regressor_run, out, dtype: str = "float16",
                passes: int = 2) -> Path:
    """The last checkpoints of `train_keypoints.py` (RGB and depth), `train_fusion.py` and
    `train_regressor.py` runs -> one bundle at `out` (`load_pretrained(out)` reads it)."""
    from patient_jax.evaluation import read_run

    rc_r, v_r = read_run(rgb_run, "keypoint", "train_keypoints.py", "--set modality=rgb ")
    rc_d, v_d = read_run(depth_run, "keypoint", "train_keypoints.py", "--set modality=depth ")
    rc_f, v_f = read_run(fusion_run, "fusion", "train_fusion.py")
    rc_g, v_g = read_run(regressor_run, "regressor", "train_regressor.py")
    for rc, mod, run in ((rc_r, "rgb", rgb_run), (rc_d, "depth", depth_run)):
        if rc.get("modality") != mod:
            raise ValueError(f"{run} is a {rc.get('modality')!r} detector, expected {mod!r}")
    if rc_r["input_size"] != rc_d["input_size"]:
        raise ValueError(f"the detectors' input sizes differ: rgb {rc_r['input_size']}, depth {rc_d['input_size']}")
    heads = {rc.get("loss", "mse") for rc in (rc_r, rc_d)}
    if len(heads) > 1:
        raise ValueError(f"the detectors were trained with different losses {sorted(heads)}; bundle a matching pair")
    h = int(rc_g.get("heatmap_size", 64))
    cfg = PredictConfig(input_size=int(rc_r["input_size"]), rgb_arch=rc_r["arch"], depth_arch=rc_d["arch"],
                        head="softmax" if heads == {"softmax"} else "linear", fusion_dim=int(rc_f["dim"]),
                        fusion_heads=int(rc_f["heads"]), fusion_grid=int(rc_f["grid"]),
                        fusion_hidden=int(rc_f["hidden"]), regressor_arch=rc_g.get("arch", "resnet18"),
                        regressor_heatmap_size=h,
                        regressor_sigma=2.0 * h / 64,  # train_regressor.pair_config's width
                        body_model=rc_g.get("body_model", "open"), passes=passes)
    body = smpl.load(cfg.body_model)
    v_f = {k: v for k, v in v_f.items() if k == "params"} if "params" in v_f else v_f
    params = PredictParams(rgb=v_r, depth=v_d, fusion=v_f, regressor=v_g, body=body, config=cfg)
    meta = {"runs": {k: str(Path(r).resolve()) for k, r in
                     (("rgb", rgb_run), ("depth", depth_run), ("fusion", fusion_run), ("regressor", regressor_run))}}
    save_bundle(params, out, dtype, meta)
    load_bundle(out, body)  # the written file checks out against the config's networks
    return Path(out)
