"""`refine`: a depth-aware fit of SMPL to one RGB-D frame, starting from `predict`'s output.

Letters: B batch, H x W the depth frame, K = 14 keypoints, J = 24 SMPL joints, V mesh
vertices, V' the fit's vertex subset (every `vertex_stride`-th vertex), P = `points` depth samples.

    pred = patient_jax.predict(params, rgbd)
    refined, aux = patient_jax.refine(params.body, pred, rgbd)   # aux["before"], aux["after"]

What is fitted: the translation, the root orientation (a rotation after `predict`'s), the 23
body joints as intrinsic XYZ Euler angles in each joint's frame (`data_synth.poses`'
convention, so that the lying-pose joint limits are boxes: after every step the angles are
projected into them), and the betas. `steps` Adam steps, learning rates per group, a cosine
decay; one jitted, vmapped function (one compile per batch shape and config).

The objective, every term a mean weighted in `RefineConfig`:
- **depth**: `points` depth pixels inside `predict`'s box that stand more than `fg_height`
  above the table (not the table, not the mattress), back-projected, each against the tangent
  plane of its nearest camera-facing mesh vertex, and each camera-facing vertex in the box
  against its nearest point; Geman-McClure `r^2 / (r^2 + sigma^2)`, sigma annealed from
  `depth_sigma_start` to `depth_sigma` over the first half of the steps.
- **free space**: no mesh vertex may be nearer to the camera than the depth measured at its
  pixel: `max(0, d - z - free_margin)`, Charbonnier-penalised (`free_sigma`). Under a cover
  the depth is the cover's and the body lies at or behind it, so the term still holds.
- **keypoints**: the model's 14 keypoints projected, against `predict`'s fused 2D
  keypoints, weighted by their confidence; Geman-McClure in px (`keypoint_sigma`).
- **pose**: the Euler angles' squared distance to the start's, in `pose_sigma` units (and
  the joint limits, by projection).
- **betas**: the standard normal prior, the mean of `betas^2`.
- **table**: no vertex more than `table_margin` below the table plane (squared, in cm).
- **contact**: the patient lies on the table: its lowest vertex no more than `contact_margin`
  above the plane (squared, in cm; one-sided, so a table fit that lies too high, the top of
  a blanket, pulls nothing up). Off by default: on 48 held-out frames it made every figure
  worse (uncovered absolute MPJPE 78.7 -> 87.8 mm at weight 0.1; the single lowest vertex
  drags the pose), though it lowered the cover2 abdomen error (46.2 -> 31.6 mm).

The table plane is `predict`'s own mattress fit of the depth frame (`geometry.mattress_plane`)
unless a calibrated `geometry.TablePlane` is given (`table=`); under a blanket that covers
the mattress the frame's own fit is the blanket's top.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

import smpl
from data_synth.poses import joint_limits
from patient_jax.geometry.table import TablePlane, mattress_plane, plane_in_camera
from patient_jax.infer.types import PredictConfig, PredictParams, Prediction, check_input
from patient_jax.xla import jit
from smpl.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["RefineConfig", "refine", "refine_loss", "euler_from_matrix", "free_space", "nearest_depth", "TERMS"]

TERMS = ("depth", "free_space", "keypoints", "pose", "limits", "betas", "table", "contact")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """`refine`'s weights and settings. `w_keypoints` and `w_free_space` (and `w_pose`, kept)
    were re-decided on the validation split (`experiments/tune_refine.py`, RESULTS.md); the
    others are as first tuned, on the synthetic test split, until issue 23 re-decides them."""

    steps: int = 100
    lr_transl: float = 0.01  # metres per Adam step (before the cosine decay)
    lr_root: float = 0.01  # radians
    lr_pose: float = 0.02  # radians
    lr_betas: float = 0.05
    w_depth: float = 1.0
    w_free_space: float = 0.005  # validation: 0.02 -> 0.005, with w_keypoints 133.5 -> 111.7 mm (abs MPJPE)
    w_keypoints: float = 0.05  # validation: 0.2 -> 0.05
    w_pose: float = 0.05
    w_limits: float = 1.0  # squared radians outside the joint limits, in units of 0.1 rad
    w_betas: float = 0.01
    w_table: float = 0.05
    w_contact: float = 0.0  # off: measured to hurt (see the module docstring)
    depth_sigma: float = 0.02  # metres (the end of the fit)
    depth_sigma_start: float = 0.1  # annealed from this to depth_sigma over the first half of the steps
    free_sigma: float = 0.01  # metres
    free_margin: float = 0.005  # metres a vertex may stand in front of the measured depth
    keypoint_sigma: float = 8.0  # px
    pose_sigma: float = 0.5  # radians
    table_margin: float = 0.01  # metres a vertex may sink below the table plane
    contact_margin: float = 0.005  # metres the lowest vertex may float above it
    fg_height: float = 0.02  # metres above the table that count as the patient's surface
    points: int = 256  # P depth samples of the patient, drawn from a grid over the box
    grid: int = 64  # the grid's side (grid^2 candidate pixels)
    vertex_stride: int = 4  # the fit uses every n-th vertex
    free_window: int = 2  # px: the free-space test uses the nearest depth within this radius (silhouette edges)
    fit_betas: bool = True

    def __post_init__(self):
        if self.steps < 0:
            raise ValueError(f"RefineConfig: steps must be >= 0, got {self.steps}")
        if not (1 <= self.points <= self.grid**2) or self.grid < 2 or self.vertex_stride < 1:
            raise ValueError(f"RefineConfig: need grid >= 2, 1 <= points <= grid^2 and vertex_stride >= 1, got "
                             f"grid {self.grid}, points {self.points}, vertex_stride {self.vertex_stride}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.startswith(("w_", "lr_")) and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig: {f.name} must be finite and >= 0, got {v}")
        for name in ("depth_sigma", "free_sigma", "keypoint_sigma", "pose_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RefineConfig: {name} must be > 0, got {getattr(self, name)}")


# --------------------------------------------------------------------------- rotations


def euler_from_matrix(R: ArrayLike) -> jax.Array:
    """`[..., 3, 3]` -> intrinsic XYZ Euler angles `[..., 3]` with `R = Rx(a) Ry(b) Rz(c)`
    (`data_synth.poses.euler_to_matrix`'s inverse for |b| < pi/2)."""
    R = jnp.asarray(R)
    b = jnp.arcsin(jnp.clip(R[..., 0, 2], -1.0, 1.0))
    a = jnp.arctan2(-R[..., 1, 2], R[..., 2, 2])
    c = jnp.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return jnp.stack([a, b, c], -1)


def _euler_to_matrix(ang):
    e = jnp.eye(3, dtype=ang.dtype)
    return (axis_angle_to_matrix(ang[..., 0:1] * e[0]) @ axis_angle_to_matrix(ang[..., 1:2] * e[1])
            @ axis_angle_to_matrix(ang[..., 2:3] * e[2]))


def _limits():
    return jnp.asarray(joint_limits()[1:], jnp.float32)  # [23, 3, 2]


# --------------------------------------------------------------------------- the terms


def _gm(r2, sigma):
    return r2 / (r2 + sigma**2)


def free_space(vertices: ArrayLike, depth: ArrayLike, K: ArrayLike, margin: float = 0.0) -> jax.Array:
    """`vertices [N, 3]` (camera frame), `depth [H, W]` metres (0 = missing), `K [3, 3]` ->
    `[N]` metres by which each vertex stands in front of the depth measured at its pixel
    (nearest pixel; 0 behind it, off the frame, or where depth is missing)."""
    v = jnp.asarray(vertices)
    d = jnp.asarray(depth)
    K = jnp.asarray(K)
    H, W = d.shape
    z = v[:, 2]
    zs = jnp.maximum(z, 1e-3)
    u = K[0, 0] * v[:, 0] / zs + K[0, 2]
    w = K[1, 1] * v[:, 1] / zs + K[1, 2]
    iu, iv = jnp.round(u).astype(jnp.int32), jnp.round(w).astype(jnp.int32)
    inside = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H) & (z > 1e-3)
    obs = jax.lax.stop_gradient(d[jnp.clip(iv, 0, H - 1), jnp.clip(iu, 0, W - 1)])
    ok = inside & (obs > 0)
    return jnp.where(ok, jnp.maximum(obs - z - margin, 0.0), 0.0)


def nearest_depth(depth: ArrayLike, radius: int) -> jax.Array:
    """`depth [H, W]` (0 = missing) -> the nearest valid depth within `radius` px (a min
    filter over the valid pixels; 0 where none). A vertex on the body's silhouette projects
    next to the mattress behind it: against this it is not in front of what was measured."""
    d = jnp.asarray(depth)
    big = jnp.where(d > 0, d, jnp.inf)
    k = 2 * radius + 1
    m = jax.lax.reduce_window(big, jnp.inf, jax.lax.min, (k, k), (1, 1), "SAME")
    return jnp.where(jnp.isfinite(m), m, 0.0)


_INCIDENCE: dict = {}


def _incidence(faces: np.ndarray, stride: int) -> np.ndarray:
    """`[V', D]` the faces around every `stride`-th vertex (padded with -1); static numpy."""
    key = (faces.shape, faces.tobytes().__hash__(), stride)
    if key not in _INCIDENCE:
        V = int(faces.max()) + 1
        rows = [[] for _ in range(V)]
        for f, tri in enumerate(faces):
            for v in tri:
                rows[v].append(f)
        rows = rows[::stride]
        D = max(1, max(len(r) for r in rows))
        out = np.full((len(rows), D), -1, np.int32)
        for i, r in enumerate(rows):
            out[i, :len(r)] = r
        _INCIDENCE[key] = out
    return _INCIDENCE[key]


def _subset_normals(v, faces: np.ndarray, stride: int):
    """Area-weighted vertex normals `[V', 3]` of every `stride`-th vertex (a gather over each
    vertex's faces: no scatter)."""
    inc = _incidence(faces, stride)
    f = faces[np.maximum(inc, 0)]  # [V', D, 3]
    fn = jnp.cross(v[f[..., 1]] - v[f[..., 0]], v[f[..., 2]] - v[f[..., 0]])
    n = jnp.sum(jnp.where((inc >= 0)[..., None], fn, 0.0), 1)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _depth_points(depth, K, box, normal, offset, cfg: RefineConfig):
    """The depth samples -> `[P, 3]` camera-frame points, `[P]` valid: of a `grid` x `grid`
    pixel grid over `box`, those that stand `fg_height` above the table (and below 1 m), `P =
    points` of them taken in a fixed pseudo-random order (all, with the rest marked invalid,
    when fewer are valid)."""
    H, W = depth.shape
    n = cfg.grid
    g = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n
    xs = box[0] - 0.5 + g * box[2]
    ys = box[1] - 0.5 + g * box[2]
    Y, X = jnp.meshgrid(ys, xs, indexing="ij")
    ix, iy = jnp.round(X).astype(jnp.int32).reshape(-1), jnp.round(Y).astype(jnp.int32).reshape(-1)
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    z = jnp.where(inside, depth[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)], 0.0)
    Kinv = jnp.linalg.inv(K)
    rays = jnp.stack([ix.astype(jnp.float32), iy.astype(jnp.float32), jnp.ones_like(z)], -1) @ Kinv.T
    pts = rays * z[:, None]
    h = pts @ normal + offset
    valid = inside & (z > 0) & (h > cfg.fg_height) & (h < 1.0)
    perm = jnp.asarray(np.random.default_rng(0).permutation(n * n).astype(np.int32))  # static: no key needed
    rank = jnp.where(valid[perm], jnp.arange(n * n), n * n)
    take = perm[jnp.minimum(jnp.sort(rank)[:cfg.points], n * n - 1)]
    ok = jnp.sort(rank)[:cfg.points] < n * n
    return pts[take], ok


def _argmin(d, axis):
    """`jnp.argmin` as a min and a masked sum of indices (XLA's CPU argmin, a variadic
    reduction, is 2-3x slower at [P, V']); ties take the smallest index."""
    m = jnp.min(d, axis, keepdims=True)
    n = d.shape[axis]
    iota = jax.lax.broadcasted_iota(jnp.int32, d.shape, axis % d.ndim)
    return jnp.min(jnp.where(d <= m, iota, n), axis).clip(0, n - 1)


def _unpack(x, start):
    """Fitted variables -> (betas, rotation matrices [J, 3, 3], transl)."""
    root = start["root"] @ axis_angle_to_matrix(x["root"])
    rot = jnp.concatenate([root[None], _euler_to_matrix(x["euler"])], 0)
    return x["betas"], rot, x["transl"]


def _terms(x, start, data, body: smpl.BodyModel, cfg: RefineConfig, anneal=None) -> dict:
    betas, rot, transl = _unpack(x, start)
    o = smpl.forward(body, betas, rot, transl)
    verts = o.vertices
    K = data["K"]
    sub = verts[::cfg.vertex_stride]
    normals = jax.lax.stop_gradient(_subset_normals(verts, np.asarray(body.faces), cfg.vertex_stride))
    facing = jnp.sum(normals * sub, -1) < 0.0  # the normal points at the camera (at the origin)
    pts, valid = data["points"], data["valid"]
    # the correspondences (nearest neighbours) are found without gradients, then the residuals are
    # differentiated through small gathers: no [P, V'] array in the backward pass
    sg = jax.lax.stop_gradient
    d2 = sg(jnp.sum(pts**2, -1)[:, None] + jnp.sum(sub**2, -1)[None, :] - 2.0 * pts @ sub.T)  # [P, V']
    nearest = _argmin(jnp.where(facing[None, :], d2, jnp.inf), -1)  # [P] camera-facing vertices only
    # point-to-plane: the residual along the nearest vertex's normal (its tangent plane), so that
    # the vertex spacing does not count as error; a tenth of the tangential offset keeps it local
    diff = pts - sub[nearest]
    nrm = normals[nearest]
    along = jnp.sum(diff * nrm, -1)
    tang = diff - along[:, None] * nrm
    r2 = along**2 + 0.01 * jnp.sum(tang**2, -1)
    vw = valid.astype(jnp.float32)
    sigma = cfg.depth_sigma if anneal is None else anneal
    to_mesh = jnp.sum(_gm(r2, sigma) * vw) / jnp.maximum(jnp.sum(vw), 1.0)
    # and the mesh to the data: each camera-facing vertex inside the box to its nearest valid point
    box = data["box"]
    uvv = sub[:, :2] / jnp.maximum(sub[:, 2:], 1e-3) * jnp.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
    in_box = sg(jnp.all((uvv >= box[:2] - 0.5) & (uvv <= box[:2] - 0.5 + box[2]), -1) & facing)
    near_p = _argmin(jnp.where(valid[:, None], d2, jnp.inf), 0)  # [V']
    mw = (in_box & jnp.any(valid)).astype(jnp.float32)
    d2v = jnp.sum((sub - pts[near_p]) ** 2, -1)
    to_data = jnp.sum(_gm(d2v, sigma) * mw) / jnp.maximum(jnp.sum(mw), 1.0)
    depth = 0.5 * (to_mesh + to_data)
    ahead = free_space(sub, data["near_depth"], K, cfg.free_margin)
    free = jnp.mean(jnp.sqrt(1.0 + (ahead / cfg.free_sigma) ** 2) - 1.0)
    kp3 = smpl.keypoints(body, o)
    zs = jnp.maximum(kp3[:, 2:], 1e-3)
    uv = kp3[:, :2] / zs * jnp.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
    e2 = jnp.sum((uv - data["keypoints"]) ** 2, -1)
    cw = data["confidence"]
    kps = jnp.sum(_gm(e2, cfg.keypoint_sigma) * cw) / jnp.maximum(jnp.sum(cw), 1e-6)
    pose = jnp.mean(((x["euler"] - start["euler"]) / cfg.pose_sigma) ** 2)
    limits = jnp.mean(_violation(x["euler"], _limits())) / 0.1**2
    betas_p = jnp.mean(betas**2)
    h = sub @ data["normal"] + data["offset"]
    table = jnp.mean((jnp.maximum(-h - cfg.table_margin, 0.0) / 0.01) ** 2)
    contact = (jnp.maximum(jnp.min(h) - cfg.contact_margin, 0.0) / 0.01) ** 2
    return {"depth": depth, "free_space": free, "keypoints": kps, "pose": pose, "limits": limits, "betas": betas_p,
            "table": table, "contact": contact}


def _total(terms: dict, cfg: RefineConfig) -> jax.Array:
    return sum(getattr(cfg, "w_" + k) * terms[k] for k in TERMS)


def _violation(e, lim):
    return jnp.sum(jnp.maximum(lim[..., 0] - e, 0.0) ** 2 + jnp.maximum(e - lim[..., 1], 0.0) ** 2, -1)


def _start(pred: dict):
    R = axis_angle_to_matrix(pred["pose"])  # [J, 3, 3]
    lim = _limits()
    e1 = euler_from_matrix(R[1:])
    # the other decomposition of the same rotation, (a + pi, pi - b, c + pi): take the one nearer the limits
    wrap = lambda a: jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi  # noqa: E731
    e2 = jnp.stack([wrap(e1[:, 0] + jnp.pi), wrap(jnp.pi - e1[:, 1]), wrap(e1[:, 2] + jnp.pi)], -1)
    euler = jnp.where((_violation(e2, lim) < _violation(e1, lim))[:, None], e2, e1)
    start = {"root": R[0], "euler": euler}
    x = {"root": jnp.zeros(3), "euler": euler, "betas": pred["betas"], "transl": pred["transl"]}
    return x, start


def _data(pred: dict, rgbd, K, table, cfg: RefineConfig):
    depth = rgbd[..., 3]
    if table is None:
        coef = mattress_plane(depth, PredictConfig().plane_stride)
        normal, offset = plane_in_camera(coef, K, depth.shape)
    else:
        normal, offset = table
    pts, valid = _depth_points(depth, K, pred["box"], normal, offset, cfg)
    return {"depth": depth, "near_depth": nearest_depth(depth, cfg.free_window), "K": K, "points": pts,
            "valid": valid, "normal": normal, "offset": offset, "keypoints": pred["keypoints"],
            "confidence": pred["confidence"], "box": pred["box"]}


def _fit_one(body, pred: dict, rgbd, K, table, cfg: RefineConfig):
    data = _data(pred, rgbd, K, table, cfg)
    x0, start = _start(pred)
    lrs = {"root": cfg.lr_root, "euler": cfg.lr_pose, "betas": cfg.lr_betas if cfg.fit_betas else 0.0,
           "transl": cfg.lr_transl}
    tx = optax.chain(optax.scale_by_adam(), optax.scale_by_schedule(
        optax.cosine_decay_schedule(1.0, max(cfg.steps, 1), alpha=0.1)))

    def loss(x, sigma):
        t = _terms(x, start, data, body, cfg, sigma)
        return _total(t, cfg), t

    def step(carry, i):
        x, opt = carry
        frac = i / max(cfg.steps - 1, 1)
        sigma = cfg.depth_sigma_start + (cfg.depth_sigma - cfg.depth_sigma_start) * jnp.minimum(2.0 * frac, 1.0)
        (l, t), g = jax.value_and_grad(loss, has_aux=True)(x, sigma)
        u, opt = tx.update(g, opt, x)
        x = jax.tree.map(lambda p, d, lr: p - lr * d, x, u, lrs)
        return (x, opt), l

    before = _terms(x0, start, data, body, cfg)
    (x, _), curve = jax.lax.scan(step, (x0, tx.init(x0)), jnp.arange(cfg.steps, dtype=jnp.float32))
    after = _terms(x, start, data, body, cfg)
    betas, rot, transl = _unpack(x, start)
    o = smpl.forward(body, betas, rot, transl)
    out = dict(pred)
    out.update(pose=matrix_to_axis_angle(rot), betas=betas, transl=transl, vertices=o.vertices,
               joints3d=o.joints, keypoints3d=smpl.keypoints(body, o))
    aux = {"before": {**before, "total": _total(before, cfg)}, "after": {**after, "total": _total(after, cfg)},
           "curve": curve, "points": jnp.sum(data["valid"])}
    return out, aux


TRACES = {"refine": 0}


def _refine_impl(body, pred: dict, rgbd, K, table, cfg: RefineConfig):
    TRACES["refine"] += 1
    tab_axis = None if table is None else (0, 0)
    return jax.vmap(_fit_one, in_axes=(None, 0, 0, 0, tab_axis, None))(body, pred, rgbd, K, table, cfg)


_refine_batch = jit(_refine_impl, static_argnums=(5,))


def refine_loss(model: smpl.BodyModel, prediction: Prediction, rgbd: ArrayLike, intrinsics: ArrayLike | None = None,
                config: RefineConfig = RefineConfig(), table: Any = None) -> dict:
    """The objective's terms `{name: [B]}` (and `total`) at `prediction`, without fitting."""
    _, aux = refine(model, prediction, rgbd, intrinsics, dataclasses.replace(config, steps=0), table)
    return aux["before"]


def refine(model: smpl.BodyModel | PredictParams, prediction: Prediction, rgbd: ArrayLike,
           intrinsics: ArrayLike | None = None, config: RefineConfig = RefineConfig(),
           table: Any = None) -> tuple[Prediction, dict]:
    """Fit SMPL to the depth (module docstring), starting from `prediction`.

    `model`: the body model `predict` used (`params.body`; a `PredictParams` is accepted).
    `prediction`: `predict`'s output, one frame or a batch. `rgbd [H, W, 4]` / `[B, H, W, 4]`
    and `intrinsics [3, 3]` / `[B, 3, 3]` as `predict` takes them (default SLP's K). `table`:
    a `geometry.TablePlane` (a calibration), or a list of one per frame, for the table
    term and the depth's table cut; default: each frame's own mattress fit.

    Returns `(refined, aux)`: a `Prediction` with pose, betas, transl, vertices, joints3d and
    keypoints3d refitted (the 2D keypoints, score, box are `predict`'s), and `aux` with the
    loss terms `before` and `after` (`{name: [B]}`, plus `total`), the total per step
    `curve [B, steps]` and the number of depth samples used `points [B]`."""
    body = model.body if isinstance(model, PredictParams) else model
    if not isinstance(body, smpl.BodyModel):
        raise ValueError(f"refine: model must be an smpl.BodyModel (params.body) or PredictParams, got "
                         f"{type(model).__name__}")
    if not isinstance(prediction, Prediction):
        raise ValueError(f"refine: prediction must be predict's Prediction, got {type(prediction).__name__}")
    if not isinstance(config, RefineConfig):
        raise ValueError(f"refine: config must be a RefineConfig, got {type(config).__name__}")
    x, K, batched = check_input(rgbd, intrinsics, "refine")
    pred = {f.name: getattr(prediction, f.name) for f in dataclasses.fields(prediction)}
    if jnp.ndim(pred["keypoints"]) == 2:
        pred = jax.tree.map(lambda a: jnp.asarray(a)[None], pred)
    B = x.shape[0]
    if jnp.shape(pred["keypoints"])[0] != B:
        raise ValueError(f"refine: the prediction holds {jnp.shape(pred['keypoints'])[0]} frame(s), rgbd {B}")
    V = body.num_vertices
    if jnp.shape(pred["vertices"])[1:] != (V, 3) or jnp.shape(pred["pose"])[1:] != (body.num_joints, 3):
        raise ValueError(f"refine: the prediction's mesh {tuple(jnp.shape(pred['vertices'])[1:])} does not fit the "
                         f"body model ({V} vertices, {body.num_joints} joints); pass the model predict used")
    if jnp.shape(pred["betas"])[-1] > body.num_betas:
        raise ValueError(f"refine: the prediction has {jnp.shape(pred['betas'])[-1]} betas, the body model "
                         f"{body.num_betas}")
    tab = None
    if table is not None:
        tables = list(table) if isinstance(table, (list, tuple)) else [table] * B
        if not all(isinstance(t, TablePlane) for t in tables):
            raise ValueError(f"refine: table must be a geometry.TablePlane (isocenter.TablePlane) or one per "
                             f"frame, got {type(table).__name__}")
        if len(tables) != B:
            raise ValueError(f"refine: {len(tables)} tables for {B} frame(s)")
        tab = (jnp.asarray(np.stack([np.asarray(t.normal, np.float32) for t in tables])),
               jnp.asarray(np.array([t.offset for t in tables], np.float32)))
    pred = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), pred)
    out, aux = _refine_batch(body, pred, x, K, tab, config)
    res = Prediction(**out)
    if not batched:
        res = jax.tree.map(lambda a: a[0], res)
        aux = jax.tree.map(lambda a: a[0], aux)
    return res, aux
