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
   frame (`geometry.mattress_plane`: inverse depth linear in pixels, refitted on what is not
   above it), and the patient is what stands more than `fg_height` above it; the box is the
   square around the foreground's robust extent. A frame with (almost) no foreground gives a
   box at the frame centre and a `presence` near 0, which scales the keypoint confidence.
2. **Both detectors** on that crop (RGB bilinear, depth nearest, normalised as in
   training, `data.inputs`: with `depth_input="table"` the depth network sees each pixel's
   height above the same fitted plane, `geometry.table.table_height`, and a validity channel), the attentive fusion score `s = P(RGB more reliable)`, the
   fused heatmaps `s * hm_rgb + (1 - s) * hm_depth`, DARK decoding. With `passes = 2`, a
   second pass on the crop the training data used (1.2 x the keypoints' box, centred)
   refines them.
3. **The mesh regressor** on Gaussian heatmaps of the fused keypoints (the synthetic pairs'
   crop; with `regressor_conf_ref > 0` each Gaussian's amplitude follows the detectors'
   confidence, as in the pairs the regressor trained on), SMPL in the depth camera's axes.
4. **Placing the mesh** (`transl`, smplx semantics: `vertices = forward(body, betas, pose,
   transl)`): the depth under the visible torso keypoints (shoulders, hips) gives the body's
   surface there; the mesh's own surface above each of those joints is matched to it along
   the camera ray. Without usable depth there, the regressor's weak-perspective scale gives
   the distance.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from data_synth.pairs import confidence_amplitude, draw_heatmaps
from patient_jax import models as M
from patient_jax.data.inputs import network_depth, network_height, network_rgb
from patient_jax.geometry.camera import crop_frames, keypoint_box
from patient_jax.geometry.table import TablePlane, mattress_plane, plane_coef, table_height
from patient_jax.infer.networks import networks
from patient_jax.infer.types import TORSO, PredictConfig, PredictParams, Prediction, check_input
from patient_jax.xla import jit

__all__ = ["predict", "predict_core", "find_patient", "place_mesh", "predict_stages", "TRACES"]


def find_patient(depth: ArrayLike, cfg: PredictConfig = PredictConfig()) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`depth [H, W]` metres (0 = missing) -> `(box [3], presence [], height [H, W])`.

    The mattress plane (`mattress_plane`): on a grid of every `plane_stride`-th pixel, inverse
    depth is fitted linearly in the pixel coordinates (a plane in the camera's frame), first on
    the pixels within 0.55 m of the nearest surface (the patient, the bed; not the floor 0.75 m
    below the mattress), then six times on those not more than 2 cm above, nor `plane_below`
    (30 cm) below, the last fit: the patient always lies above the plane, so the fit sinks onto the mattress.
    `height` is the plane's depth minus the frame's (metres above it, 0 where missing); the
    foreground (height > `fg_height`) gives the box: the 1st-99th percentile extent in x
    and y, `fg_box_scale` x its longer side, centred."""
    box, presence, height, _ = _find_patient(depth, cfg)
    return box, presence, height


def _find_patient(depth, cfg, coef=None):
    """`find_patient`, and the mattress plane's `coef [3]` it fitted (or was given: a calibration)."""
    d = jnp.asarray(depth, jnp.float32)
    H, W = d.shape
    if coef is None:
        coef = mattress_plane(d, cfg.plane_stride, cfg.plane_below)
    Y, X = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    zp = 1.0 / jnp.maximum(coef[0] * X / W + coef[1] * Y / H + coef[2], 1e-3)
    height = jnp.where(d > 0, zp - d, 0.0)
    fg = (height > cfg.fg_height) & (height < 1.0)
    n = jnp.sum(fg)
    presence = jnp.clip(n / (cfg.fg_min_fraction * H * W), 0.0, 1.0)

    def extent(counts):
        # the (n // 100)-th and (n - 1 - n // 100)-th of the foreground's sorted pixel coordinates,
        # from the count of foreground pixels per column (row): the k-th smallest coordinate is the
        # first whose cumulative count exceeds k (exact, as a sort of the H * W coordinates, and
        # linear in the pixels)
        cum = jnp.cumsum(counts)
        pick = lambda k: jnp.searchsorted(cum, k, side="right").astype(jnp.float32)  # noqa: E731
        return pick(n // 100), pick(n - 1 - n // 100)

    x_lo, x_hi = extent(jnp.sum(fg, axis=0, dtype=jnp.int32))
    y_lo, y_hi = extent(jnp.sum(fg, axis=1, dtype=jnp.int32))
    ok = n >= 16
    cx = jnp.where(ok, (x_lo + x_hi) / 2, (W - 1) / 2)
    cy = jnp.where(ok, (y_lo + y_hi) / 2, (H - 1) / 2)
    side = jnp.where(ok, cfg.fg_box_scale * jnp.maximum(x_hi - x_lo, y_hi - y_lo) + 1.0, float(max(H, W)))
    side = jnp.maximum(side, 32.0)
    # box corner in the crops' convention: centre c = x0 + side / 2 - 0.5
    box = jnp.stack([cx + 0.5 - side / 2, cy + 0.5 - side / 2, side])
    return box, presence, height, coef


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


def _detect(params: PredictParams, nets, rgb01, depth, table, box):
    """Both detectors and the fusion on the crop `box`; `table [H, W, 2]`: the height above the
    mattress plane and the validity (`depth_input="table"`), else unused."""
    cfg = params.config
    S = cfg.input_size
    net_rgb, net_depth, fusion, _ = nets
    c_rgb = crop_frames(rgb01, box, S, 1)
    if cfg.depth_input == "table":
        c_tab = crop_frames(table, box, S, 0)  # outside the frame: height 0, invalid
        x_dep = network_height(c_tab[None, ..., :1], c_tab[None, ..., 1:])
    else:
        x_dep = network_depth(crop_frames(depth[..., None], box, S, 0)[None])
    hm_r, aux_r = net_rgb.apply(params.rgb, network_rgb(c_rgb)[None])
    hm_d, aux_d = net_depth.apply(params.depth, x_dep)
    fused, aux_f = fusion.apply(params.fusion, aux_r["features"], aux_d["features"], hm_r, hm_d)
    h = hm_r.shape[1]

    def decode(hm):
        xy, _ = M.decode_heatmaps(hm[0], "dark")
        return M.heatmap_to_image(xy, box, h)

    conf = M.peak_mass(fused[0])  # the heatmap's share of its mass in the 3 x 3 px around its peak
    return {"keypoints": decode(fused), "rgb": decode(hm_r), "depth": decode(hm_d), "score": aux_f["score"][0],
            "confidence": conf}


def _regressor_input(kp, conf, cfg: PredictConfig):
    h = cfg.regressor_heatmap_size
    box = keypoint_box(kp, cfg.regressor_padding)
    k2 = (kp - box[None, :2]) * (h / box[2]) - 0.5
    inside = jnp.all((k2 >= -0.5) & (k2 < h - 0.5), -1).astype(jnp.float32)
    amp = confidence_amplitude(conf, cfg.regressor_conf_ref)
    return draw_heatmaps(k2, inside, h, cfg.regressor_sigma, amp), box


def place_mesh(cfg: PredictConfig, kp, depth, K, verts, kp3d, cam, reg_box) -> jax.Array:
    """`transl [3]` that places the root-relative mesh (`verts [V, 3]`, `kp3d [K, 3]`, camera axes)
    in the camera's frame: `kp [K, 2]` the fused keypoints (px), `depth [H, W]` metres, `K [3, 3]`,
    `cam [3]` the regressor's weak-perspective camera on its crop `reg_box [3]` (step 4 above)."""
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


def _predict_one(params: PredictParams, rgbd, K, table=None):
    cfg = params.config
    nets = networks(cfg)
    rgb01, depth = rgbd[..., :3], rgbd[..., 3]
    coef = None if table is None else plane_coef(table[0], table[1], K, depth.shape)
    box0, presence, _, coef = _find_patient(depth, cfg, coef)
    if cfg.depth_input == "table":
        h, valid = table_height(depth, K, coef)
        table = jnp.stack([h, valid.astype(jnp.float32)], -1)
    else:
        table = None

    def one_pass(_, carry):  # a loop, so that the detectors are compiled once for both passes
        box, _, _ = carry
        det = _detect(params, nets, rgb01, depth, table, box)
        return keypoint_box(det["keypoints"], cfg.crop_padding), det, box

    det0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: _detect(params, nets, rgb01, depth, table, box0)))
    _, det, box = jax.lax.fori_loop(0, cfg.passes, one_pass, (box0, det0, box0))
    kp = det["keypoints"]
    hm, reg_box = _regressor_input(kp, det["confidence"], cfg)
    out, _ = nets[3].apply(params.regressor, hm[None])
    body = params.body
    o = smpl.forward(body, out["betas"], out["rotmat"])
    root = o.joints[0, 0]
    verts, joints = o.vertices[0] - root, o.joints[0] - root
    kp3d = smpl.keypoints(body, o)[0] - root
    t = place_mesh(cfg, kp, depth, K, verts, kp3d, out["cam"][0], reg_box)
    # smplx semantics: forward(body, betas, pose, transl) puts the root joint at root + transl
    return {"keypoints": kp, "confidence": det["confidence"] * presence, "keypoints_rgb": det["rgb"],
            "keypoints_depth": det["depth"], "score": det["score"], "box": box, "presence": presence,
            "pose": out["pose"][0].reshape(-1, 3), "betas": out["betas"][0], "transl": t - root,
            "vertices": verts + t, "joints3d": joints + t, "keypoints3d": kp3d + t}


TRACES = {"predict": 0}  # how often the jitted predict was traced (a test counts recompiles)


def _predict_impl(params: PredictParams, rgbd: jax.Array, K: jax.Array, table=None) -> Prediction:
    TRACES["predict"] += 1
    return Prediction(**jax.vmap(_predict_one, in_axes=(None, 0, 0, None if table is None else (0, 0)))(
        params, rgbd, K, table))


# the project's CPU compiler options (patient_jax.xla): faster to compile and to run
_predict_batch = jit(_predict_impl)


def predict_core(params: PredictParams, rgbd: jax.Array, K: jax.Array) -> Prediction:
    """`predict`'s traceable core, for callers that trace it themselves (`jax.export`, their own
    `jit`): `rgbd [B, H, W, 4]` float32 with RGB in [0, 1] and depth in metres, `K [B, 3, 3]`;
    no input checks (`predict` makes them) and no calibrated table."""
    return _predict_impl(params, rgbd, K)


def predict_stages(params: PredictParams) -> list[tuple[str, Any]]:
    """`predict`'s steps one at a time, for profiling: `[(name, fn)]` in order, each `fn(state)`
    a jitted function of the dict the previous steps produced (start with `{"rgbd": [B, H, W, 4],
    "K": [B, 3, 3]}`) returning the new entries. Together they compute what one detector pass
    of `predict` computes (`passes = 2` runs the crop and detector steps twice), but each step
    is its own XLA computation with its inputs and outputs in memory: the sum of their times
    against `predict`'s shows what fusing them into one computation buys or costs."""
    if not isinstance(params, PredictParams):
        raise ValueError(f"predict_stages: params must be a PredictParams (load_pretrained / load_bundle), got "
                         f"{type(params).__name__}")
    cfg = params.config
    net_rgb, net_depth, fusion, regressor = networks(cfg)
    S = cfg.input_size

    def finder(rgbd, K):
        depth = rgbd[..., 3]
        box, presence, _, coef = _find_patient(depth, cfg)
        out = {"box": box, "presence": presence}
        if cfg.depth_input == "table":
            h, valid = table_height(depth, K, coef)
            out["table"] = jnp.stack([h, valid.astype(jnp.float32)], -1)
        return out

    def crops(rgbd, box, table=None):
        x_rgb = network_rgb(crop_frames(rgbd[..., :3], box, S, 1))
        if table is not None:
            c_tab = crop_frames(table, box, S, 0)
            x_dep = network_height(c_tab[None, ..., :1], c_tab[None, ..., 1:])[0]
        else:
            x_dep = network_depth(crop_frames(rgbd[..., 3:], box, S, 0)[None])[0]
        return {"x_rgb": x_rgb, "x_depth": x_dep}

    def decoding(fused, hm_r, hm_d, box):
        h = fused.shape[0]
        dec = lambda hm: M.heatmap_to_image(M.decode_heatmaps(hm, "dark")[0], box, h)  # noqa: E731
        p = fused / jnp.maximum(jnp.sum(fused, axis=(0, 1), keepdims=True), 1e-9)
        win = jax.lax.reduce_window(p, 0.0, jax.lax.add, (3, 3, 1), (1, 1, 1), "SAME")
        return {"keypoints": dec(fused), "keypoints_rgb": dec(hm_r), "keypoints_depth": dec(hm_d),
                "confidence": jnp.max(win, axis=(0, 1))}

    def regressor_input(kp, conf):
        hm, reg_box = _regressor_input(kp, conf, cfg)
        return {"reg_hm": hm, "reg_box": reg_box}

    def body_model(body, betas, rotmat):
        o = smpl.forward(body, betas, rotmat)
        return {"verts": o.vertices - o.joints[:, :1], "kp3d": smpl.keypoints(body, o) - o.joints[:, :1]}

    def placement(kp, rgbd, K, verts, kp3d, cam, reg_box):
        return {"transl": place_mesh(cfg, kp, rgbd[..., 3], K, verts, kp3d, cam, reg_box)}

    j_finder, j_crops, j_decoding, j_reg_in, j_place = (jit(jax.vmap(f)) for f in (
        finder, crops, decoding, regressor_input, placement))
    j_rgb, j_depth, j_fusion, j_reg, j_body = (jit(f) for f in (
        net_rgb.apply, net_depth.apply, fusion.apply, regressor.apply, body_model))

    def rgb_detector(st):
        hm, aux = j_rgb(params.rgb, st["x_rgb"])
        return {"hm_rgb": hm, "feat_rgb": aux["features"]}

    def depth_detector(st):
        hm, aux = j_depth(params.depth, st["x_depth"])
        return {"hm_depth": hm, "feat_depth": aux["features"]}

    def fuse(st):
        fused, aux = j_fusion(params.fusion, st["feat_rgb"], st["feat_depth"], st["hm_rgb"], st["hm_depth"])
        return {"fused": fused, "score": aux["score"]}

    def mesh_regressor(st):
        out = j_reg_in(st["keypoints"], st["confidence"])
        reg, _ = j_reg(params.regressor, out["reg_hm"])
        return {**out, "betas": reg["betas"], "rotmat": reg["rotmat"], "cam": reg["cam"]}

    return [("finder", lambda st: j_finder(st["rgbd"], st["K"])),
            ("crops", lambda st: j_crops(st["rgbd"], st["box"], *((st["table"],) if "table" in st else ()))),
            ("rgb detector", rgb_detector), ("depth detector", depth_detector), ("fusion", fuse),
            ("decoding", lambda st: j_decoding(st["fused"], st["hm_rgb"], st["hm_depth"], st["box"])),
            ("regressor", mesh_regressor),
            ("SMPL", lambda st: j_body(params.body, st["betas"], st["rotmat"])),
            ("placement", lambda st: j_place(st["keypoints"], st["rgbd"], st["K"], st["verts"], st["kp3d"],
                                             st["cam"], st["reg_box"]))]


def predict(params: PredictParams, rgbd: ArrayLike, intrinsics: ArrayLike | None = None,
            table: Any = None) -> Prediction:
    """Keypoints, the fusion score and a metric mesh from RGB-D frames.

    `rgbd [H, W, 4]` or `[B, H, W, 4]`: channels 0-2 RGB registered to the depth frame
    (floats in [0, 1], or 0-255 values, which are scaled), channel 3 depth in metres
    (0 = missing); what `SLPDataset` gives, stacked. `intrinsics [3, 3]` or `[B, 3, 3]`:
    the depth camera's K (default SLP's, `data_synth.slp_layout.DEPTH_K`). `table`: a calibrated
    `geometry.TablePlane` (or one per frame) instead of each frame's own mattress fit, for the
    patient finder and the depth branch's height (the isocentering workflow has one; a frame's
    own fit can fail when a raised limb or a lateral patient stands far above the mattress).
    Returns a `Prediction` with a leading batch axis (kept for batched input, dropped for one frame)."""
    if not isinstance(params, PredictParams):
        raise ValueError(f"predict: params must be a PredictParams (load_pretrained / load_bundle), got "
                         f"{type(params).__name__}")
    x, K, batched = check_input(rgbd, intrinsics)
    tab = None
    if table is not None:
        tables = list(table) if isinstance(table, (list, tuple)) else [table] * x.shape[0]
        if not all(isinstance(t, TablePlane) for t in tables):
            raise ValueError(f"predict: table must be a geometry.TablePlane (a calibration) or one per frame, got "
                             f"{type(table).__name__}")
        if len(tables) != x.shape[0]:
            raise ValueError(f"predict: {len(tables)} tables for {x.shape[0]} frame(s)")
        normals = np.stack([np.asarray(t.normal, np.float32).reshape(-1) for t in tables])
        offsets = np.array([t.offset for t in tables], np.float32)
        if normals.shape[1] != 3 or not (np.all(np.isfinite(normals)) and np.all(np.isfinite(offsets))):
            raise ValueError(f"predict: a table's normal must be 3 finite numbers and its offset finite, got normals "
                             f"of shape {normals.shape[1:]}, offsets {offsets.tolist()}")
        tab = (jnp.asarray(normals), jnp.asarray(offsets))
    out = _predict_batch(params, x, K, tab)
    return out if batched else jax.tree.map(lambda a: a[0], out)
