"""Synthetic RGB-D patient scenes, SLP-like: a patient on a mattress under an optional cover.

Letters: V body vertices, F body faces, K = 14 keypoints, J = 24 joints,
H x W image (depth 512 x 424, RGB 1024 x 576, as SLP), B batch.

Frames (metres). The *table frame* is `data_synth.poses`': Y up, the
mattress top is y = 0, the long axis along Z with the head towards -Z. The
mattress spans x in [-0.45, 0.45], z in [-0.975, 0.975] and is 0.14 m thick
on a bed frame; the floor is at y = -0.75, walls around. Cameras follow
OpenCV (x right, y down, z forward): `x_cam = R @ x_table + t`. The depth
camera hangs about 2.1 m above the mattress looking down (image up = head
end); the RGB camera sits beside it (`rgb_baseline` along the depth
camera's x axis), as on SLP's rig.

A scene is made in two steps:

    subject = sample_subject(key, model, cfg)              # betas and looks
    scene = sample_scene(key, model, cfg, subject)         # pose, placement, cameras, cover
    frame = render_scene(key, model, scene, cover, cfg)    # cover: 0 uncover, 1 cover1, 2 cover2

`render_scene` is jittable and vmappable (over scenes, covers and keys);
`render_scenes` is its jitted vmap. The body rests on the mattress (its
lowest vertex `sink` below the top, 0-5 mm) with the head on a pillow whose
top follows the body's lower envelope. The cover is a height field over the
mattress: the body's upper envelope (3 x 3 max-filtered so that no body
point between grid nodes pokes through), draped with a parabolic fall-off,
smoothed, thickened and folded, never below the body; it ends at the hips
(half), the chest (three-quarter) or the neck (full).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth import render, slp_layout
from data_synth.poses import sample_pose
from data_synth.rng import Draws
from smpl.rotations import axis_angle_to_matrix

__all__ = ["COVERS", "COVERAGE", "MATERIALS", "LAB_CONFIGS", "SceneConfig", "lab_config", "sample_subject", "sample_scene", "sample_scenes",
           "render_scene", "render_scenes", "empty_table", "scene_geometry", "body_materials", "plane_homography"]

COVERS = slp_layout.COVERS  # defined once, with the SLP layout
COVERAGE = ("half", "three_quarter", "full")
MATERIALS = ("none", "floor", "wall", "frame", "mattress", "pillow", "cover", "skin", "gown", "pants", "hair",
             "mask")
_M = {n: i for i, n in enumerate(MATERIALS)}
_J = {n: i for i, n in enumerate(smpl.SMPL_JOINT_NAMES)}

MATTRESS = dict(x=(-0.45, 0.45), y=(-0.14, 0.0), z=(-0.975, 0.975))
FRAME = dict(x=(-0.48, 0.48), y=(-0.24, -0.14), z=(-1.0, 1.0))
FLOOR_Y = -0.75


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything a scene is made of (SLP-like defaults)."""

    # cameras: (fx, fy), (cx, cy), (width, height)
    depth_focal: tuple = (slp_layout.DEPTH_FOCAL, slp_layout.DEPTH_FOCAL)  # SLP's depth camera
    depth_principal: tuple = slp_layout.DEPTH_PRINCIPAL
    depth_size: tuple = slp_layout.DEPTH_SIZE
    rgb_focal: tuple = (700.0, 700.0)
    rgb_principal: tuple = (287.5, 511.5)
    rgb_size: tuple = (576, 1024)
    cam_height: tuple = (2.0, 2.2)  # depth camera above the mattress top
    cam_shift: float = 0.05  # +- metres of the camera over the table centre
    max_tilt: float = 0.04  # radians
    rgb_baseline: float = 0.025  # metres along the depth camera's x (parallax of joints 0.6 m above the mattress < 2 px)
    rgb_max_rot: float = 0.01  # radians of relative rotation
    # patient
    betas_sigma: float = 1.0
    lying_probs: tuple = (0.6, 0.15, 0.15, 0.1)
    max_sink: float = 0.005  # lowest body vertex below the mattress top, metres
    body_shift: tuple = (0.06, 0.05)  # +- metres (x across, z along)
    head_z: float = -0.72  # where the head joint goes along the table (mattress ends at -0.975)
    # pillow
    pillow_size: tuple = (0.6, 0.4)  # x, z metres
    pillow_height: tuple = (0.05, 0.10)
    pillow_cell: float = 0.015
    # cover (a height field over the mattress, overhanging its sides)
    cover_cell: float = 0.02
    cover_overhang: float = 0.06
    coverage_probs: tuple = (0.15, 0.25, 0.6)  # half, three-quarter, full
    thickness: tuple = (0.003, 0.025)  # cover1 sheet, cover2 blanket
    drape: tuple = (12.0, 6.0)  # parabolic fall-off (1/m) beside the body: sheet, blanket
    smooth_cells: tuple = (1.0, 2.5)  # Gaussian smoothing (grid cells)
    folds: tuple = (0.008, 0.015)  # fold amplitude, metres
    mask_prob: float = 0.2  # face mask
    # room and light (the shifted domain, `lab_config("simLab")`, changes these)
    floor_y: float = FLOOR_Y  # floor height; the mattress top is y = 0
    room_half: tuple = (1.6, 2.6)  # walls at x = +-, z = +- (metres)
    floor_colour: tuple = (0.2, 0.6)  # (lo, hi) of each linear-RGB channel
    wall_colour: tuple = (0.5, 0.85)
    mattress_colour: tuple = (0.5, 0.9)
    sheet_colour: tuple = ((0.55, 0.95), (0.3, 0.9))  # the two pattern colours of cover1
    blanket_colour: tuple = ((0.05, 0.7), (0.05, 0.7))  # and of cover2
    light_xy: float = 0.5  # light direction (a, b, 1) in the table frame, a, b ~ U(-light_xy, light_xy)
    ambient: float = 0.35  # shading = ambient + (1 - ambient) * max(n . l, 0)
    # depth sensor
    depth_noise: float = 0.0005  # sigma = depth_noise * z^2 (metres, z in metres)
    edge_jump: float = 0.03  # a depth jump above this to a neighbour is a discontinuity
    edge_drop_prob: float = 0.5
    dropout_prob: float = 0.002
    # RGB
    color_noise: float = 0.015
    # rasterizer (tile, max_tiles) per camera (see data_synth.render)
    depth_raster: tuple = (3, 64_000)
    rgb_raster: tuple = (4, 120_000)

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"SceneConfig: {msg}")
        for name in ("coverage_probs", "lying_probs"):
            p = getattr(self, name)
            if any(x < 0 for x in p) or abs(sum(p) - 1) > 1e-6:
                bad(f"{name} must be probabilities summing to 1, got {p}")
        if not 0 < self.cam_height[0] <= self.cam_height[1]:
            bad(f"cam_height must be 0 < lo <= hi, got {self.cam_height}")
        for name in ("depth_size", "rgb_size"):
            if len(getattr(self, name)) != 2 or min(getattr(self, name)) < 1:
                bad(f"{name} must be (width, height) >= 1, got {getattr(self, name)}")
        for name in ("mask_prob", "edge_drop_prob", "dropout_prob"):
            if not 0 <= getattr(self, name) <= 1:
                bad(f"{name} must be a probability, got {getattr(self, name)}")
        if self.cover_cell <= 0 or self.pillow_cell <= 0:
            bad("cover_cell and pillow_cell must be > 0")
        if not self.floor_y < FRAME["y"][0]:
            bad(f"floor_y must be below the bed frame ({FRAME['y'][0]} m), got {self.floor_y}")
        if not (self.room_half[0] > FRAME["x"][1] and self.room_half[1] > FRAME["z"][1]):
            bad(f"room_half must put the walls outside the bed, got {self.room_half}")
        if not 0 <= self.ambient <= 1:
            bad(f"ambient must be in [0, 1], got {self.ambient}")

    @property
    def depth_K(self) -> np.ndarray:
        return _intrinsics(self.depth_focal, self.depth_principal)

    @property
    def rgb_K(self) -> np.ndarray:
        return _intrinsics(self.rgb_focal, self.rgb_principal)


# The labs `patient-jax synth-slp --lab` renders. danaLab is the SLP-like training domain;
# simLab stands in for the paper's cross-domain (CT room) data, test only: a higher bed in
# a bigger room, the camera further up, other colours and light, thicker and looser covers.
LAB_CONFIGS = {
    "danaLab": SceneConfig(),
    "simLab": SceneConfig(cam_height=(2.4, 2.6), cam_shift=0.1, max_tilt=0.06, floor_y=-0.95,
                          room_half=(2.2, 3.4), floor_colour=(0.5, 0.8), wall_colour=(0.2, 0.45),
                          mattress_colour=(0.15, 0.4), sheet_colour=((0.2, 0.5), (0.1, 0.4)),
                          blanket_colour=((0.5, 0.9), (0.4, 0.8)), light_xy=1.0, ambient=0.2,
                          thickness=(0.006, 0.035), drape=(8.0, 4.0), folds=(0.012, 0.025)),
}


def lab_config(lab: str) -> SceneConfig:
    """The `SceneConfig` of a lab (`LAB_CONFIGS`): "danaLab" or "simLab"."""
    if lab not in LAB_CONFIGS:
        raise ValueError(f"unknown lab {lab!r}; choose one of {sorted(LAB_CONFIGS)}")
    return LAB_CONFIGS[lab]


def _intrinsics(f, c):
    return np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]], np.float32)


# ---------------------------------------------------------------- static geometry

def _grid(xs: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Faces `[2 (nx-1)(nz-1), 3]` of a height-field grid with nodes `i * nz + j`,
    wound so that their normals point up (+Y)."""
    nx, nz = len(xs), len(zs)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(nz - 1), indexing="ij")
    a, b, c, d = i * nz + j, i * nz + j + 1, (i + 1) * nz + j, (i + 1) * nz + j + 1
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([c, b, d], -1).reshape(-1, 3)])
    # check the winding on a flat grid: cross(v1 - v0, v2 - v0) must point to +Y
    v = np.stack(np.meshgrid(xs, zs, indexing="ij"), -1).reshape(-1, 2)
    p = np.stack([v[:, 0], np.zeros(len(v)), v[:, 1]], -1)
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    if n[0, 1] < 0:
        f = f[:, [0, 2, 1]]
    return f.astype(np.int32)


@dataclasses.dataclass(frozen=True)
class _Grids:
    pillow_x: np.ndarray
    pillow_z: np.ndarray
    cover_x: np.ndarray
    cover_z: np.ndarray
    pillow_faces: np.ndarray
    cover_faces: np.ndarray


def _grids(cfg: SceneConfig) -> _Grids:
    px = np.arange(-cfg.pillow_size[0] / 2, cfg.pillow_size[0] / 2 + 1e-9, cfg.pillow_cell)
    pz = np.arange(-cfg.pillow_size[1] / 2, cfg.pillow_size[1] / 2 + 1e-9, cfg.pillow_cell)
    half = MATTRESS["x"][1] + cfg.cover_overhang
    cx = np.arange(-half, half + 1e-9, cfg.cover_cell)
    cz = np.arange(MATTRESS["z"][0] - cfg.cover_overhang, MATTRESS["z"][1] + 1e-9, cfg.cover_cell)
    return _Grids(px, pz, cx, cz, _grid(px, pz), _grid(cx, cz))


def body_materials(model: smpl.BodyModel) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Static per-face materials of a body from its rest pose and skinning weights:
    `(material [F], forearm [F] bool, face_mask_region [F] bool)`; hair on top and
    back of the head, gown over the torso and upper arms, pants on the legs, skin
    elsewhere (forearms skin or gown: the subject's sleeves)."""
    w = jnp.asarray(model.lbs_weights)
    v = jnp.asarray(model.v_template)
    j = smpl.rest_joints(model, jnp.zeros((model.num_betas,)))
    f = np.asarray(model.faces)
    fd = jnp.argmax(w, 1)[f[:, 0]]
    gown = [_J[n] for n in ("Pelvis", "Spine1", "Spine2", "Spine3", "L_Collar", "R_Collar", "L_Shoulder",
                            "R_Shoulder")]
    pants = [_J[n] for n in ("L_Hip", "R_Hip", "L_Knee", "R_Knee")]
    mat = jnp.full(len(f), _M["skin"], jnp.int32)
    mat = jnp.where(jnp.isin(fd, jnp.array(gown)), _M["gown"], mat)
    mat = jnp.where(jnp.isin(fd, jnp.array(pants)), _M["pants"], mat)
    head = j[_J["Head"]]
    fc = v[f].mean(1)
    is_head = fd == _J["Head"]
    hair = is_head & ((fc[:, 1] > head[1] + 0.09) | ((fc[:, 2] < head[2] - 0.01) & (fc[:, 1] > head[1] - 0.02)))
    mat = jnp.where(hair, _M["hair"], mat)
    forearm = (fd == _J["L_Elbow"]) | (fd == _J["R_Elbow"])
    mask = is_head & (fc[:, 2] > head[2] + 0.04) & (fc[:, 1] > head[1] - 0.07) & (fc[:, 1] < head[1] + 0.03)
    mask |= (fd == _J["Neck"]) & (fc[:, 2] > j[_J["Neck"], 2] + 0.05) & (fc[:, 1] > head[1] - 0.07)
    return mat, forearm, mask


def plane_homography(K, R, t) -> np.ndarray:
    """`[3, 3]` homography from table-plane coordinates `(x, z, 1)` (y = 0) to image pixels."""
    K, R, t = (np.asarray(a, np.float64) for a in (K, R, t))
    return K @ np.stack([R[:, 0], R[:, 2], t], 1)


# ---------------------------------------------------------------- sampling

@partial(jax.jit, static_argnames=("cfg",))  # jitted: run eagerly, every op would compile apart
def sample_subject(key: jax.Array, model: smpl.BodyModel, cfg: SceneConfig = SceneConfig()) -> dict:
    """Betas and looks of one subject: `betas [S]`, colours (linear RGB) of skin,
    hair, gown, pants, and `long_sleeves`."""
    d = Draws(key, model.num_betas + 9)  # one threefry call for every draw (data_synth.rng)
    betas = cfg.betas_sigma * d.normal((model.num_betas,))
    light, dark = jnp.array([0.85, 0.62, 0.5]), jnp.array([0.28, 0.16, 0.1])
    skin = light + d.take() * (dark - light)
    hair = jnp.array([0.05, 0.04, 0.03]) + d.take() * jnp.array([0.5, 0.4, 0.25])
    gown = d.uniform((3,), 0.1, 0.85)
    pants = d.uniform((3,), 0.05, 0.6)
    return dict(betas=betas, skin=skin, hair=hair, gown=gown, pants=pants, long_sleeves=d.bernoulli(0.5))


def _camera(d: Draws, cfg: SceneConfig):
    """The depth and RGB cameras (9 draws from `d`)."""
    height = d.uniform((), cfg.cam_height[0], cfg.cam_height[1])
    shift = d.uniform((2,), -cfg.cam_shift, cfg.cam_shift)
    r_down = jnp.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    tilt = d.uniform((3,), -cfg.max_tilt, cfg.max_tilt)
    R = axis_angle_to_matrix(tilt) @ r_down
    centre = jnp.array([shift[0], height, shift[1]])
    t = -R @ centre
    # RGB camera beside it
    R_rel = axis_angle_to_matrix(d.uniform((3,), -cfg.rgb_max_rot, cfg.rgb_max_rot))
    R_rgb = R_rel @ R
    centre_rgb = centre + R[0] * cfg.rgb_baseline  # along the depth camera's x axis
    return R, t, R_rgb, -R_rgb @ centre_rgb


@partial(jax.jit, static_argnames=("cfg",))  # jitted: run eagerly, every op would compile apart
def sample_scene(key: jax.Array, model: smpl.BodyModel, cfg: SceneConfig = SceneConfig(),
                 subject: dict | None = None, pose: jax.Array | None = None) -> dict:
    """One frame's scene: pose (sampled unless given, `[J, 3]` in the table frame),
    body placement, pillow, cameras, cover shape and colours, lighting.

    Returns a dict of arrays (all traced; vmappable): the subject's entries, `pose [J, 3]`,
    `transl [3]`, `lying`, `coverage` (index into COVERAGE), `mask_on`, cameras
    `depth_R, depth_t, rgb_R, rgb_t`, and appearance parameters.
    """
    ks = jax.random.split(key, 3)
    d = Draws(ks[2], 59)  # one threefry call for the scene's draws (data_synth.rng)
    if subject is None:
        subject = sample_subject(ks[0], model, cfg)
    lying = jnp.int32(-1)
    if pose is None:
        sp = sample_pose(ks[1], lying_probs=cfg.lying_probs)
        pose, lying = sp["pose"], sp["lying"].astype(jnp.int32)
    if jnp.size(pose) != 72:
        raise ValueError(f"sample_scene: pose must be [24, 3] or [72] axis-angle, got shape {jnp.shape(pose)}")
    pose = jnp.asarray(pose, jnp.float32).reshape(24, 3)
    out = smpl.forward(model, subject["betas"], pose)
    v = out.vertices
    sink = d.uniform((), 0.0, cfg.max_sink)
    shift = d.uniform((2,), -1.0, 1.0) * jnp.asarray(cfg.body_shift)
    head = out.joints[_J["Head"]]
    transl = jnp.array([shift[0] - out.joints[0, 0], -jnp.min(v[:, 1]) - sink, cfg.head_z + shift[1] - head[2]])
    R, t, R_rgb, t_rgb = _camera(d, cfg)
    cov = d.choice(cfg.coverage_probs)

    def colour(lo, hi):
        return d.uniform((3,), lo, hi)

    scene = dict(subject)
    scene.update(
        pose=pose, transl=transl, lying=lying, sink=sink, coverage=cov.astype(jnp.int32),
        cover_cut_jitter=d.uniform((), -0.04, 0.04),
        cover_cut_slant=d.uniform((), -0.1, 0.1),
        mask_on=d.bernoulli(cfg.mask_prob),
        depth_R=R, depth_t=t, rgb_R=R_rgb, rgb_t=t_rgb,
        pillow_height=d.uniform((), cfg.pillow_height[0], cfg.pillow_height[1]),
        pillow_dx=d.uniform((), -0.04, 0.04),
        fold_freq=d.uniform((4, 2), -25.0, 25.0),
        fold_phase=d.uniform((4,), 0.0, 2 * np.pi),
        sheet_a=colour(*cfg.sheet_colour[0]), sheet_b=colour(*cfg.sheet_colour[1]),
        blanket_a=colour(*cfg.blanket_colour[0]), blanket_b=colour(*cfg.blanket_colour[1]),
        pattern=d.randint((2,), 0, 3),  # per cover: plain, stripes, checks
        pattern_period=d.uniform((2,), 0.04, 0.15),
        pattern_angle=d.uniform((2,), 0.0, np.pi),
        mattress=colour(*cfg.mattress_colour), floor=colour(*cfg.floor_colour),
        wall=colour(*cfg.wall_colour),
        light=jnp.concatenate([d.uniform((2,), -cfg.light_xy, cfg.light_xy), jnp.ones(1)]),
    )
    assert d.used == 59
    return scene


@partial(jax.jit, static_argnames=("cfg",))
def sample_scenes(keys: jax.Array, model: smpl.BodyModel, cfg: SceneConfig = SceneConfig(),
                  subject: dict | None = None) -> dict:
    """`sample_scene` over `keys [B]` (one compile per batch size; a `jax.vmap` of
    `sample_scene` called afresh would trace and compile again each time)."""
    return jax.vmap(lambda k: sample_scene(k, model, cfg, subject))(keys)


# ---------------------------------------------------------------- geometry

def _scatter_grid(xs, zs, pts, vals, reduce):
    """Nearest-cell reduction of `vals` at `pts [N, 2]` (x, z) onto the grid nodes."""
    dx, dz = xs[1] - xs[0], zs[1] - zs[0]
    i = jnp.round((pts[:, 0] - xs[0]) / dx).astype(jnp.int32)
    j = jnp.round((pts[:, 1] - zs[0]) / dz).astype(jnp.int32)
    ok = (i >= 0) & (i < len(xs)) & (j >= 0) & (j < len(zs))
    idx = jnp.where(ok, i * len(zs) + j, len(xs) * len(zs))
    fill = -jnp.inf if reduce == "max" else jnp.inf
    g = jnp.full((len(xs) * len(zs) + 1,), fill)
    g = g.at[idx].max(vals) if reduce == "max" else g.at[idx].min(vals)
    return g[:-1].reshape(len(xs), len(zs))


def _filter3(g, op):
    p = jnp.pad(g, 1, mode="edge")
    stack = jnp.stack([p[a:a + g.shape[0], b:b + g.shape[1]] for a in range(3) for b in range(3)])
    return op(stack, axis=0)


def _parabolic_dilation(g, c, cell, radius):
    """max over |d| <= radius cells of g(p + d) - c (d * cell)^2, separably along both axes."""
    for axis in (0, 1):
        p = jnp.pad(g, [(radius, radius) if a == axis else (0, 0) for a in range(2)], constant_values=-jnp.inf)
        n = g.shape[axis]
        outs = [jax.lax.slice_in_dim(p, radius + d, radius + d + n, axis=axis) - c * (d * cell) ** 2
                for d in range(-radius, radius + 1)]
        g = jnp.max(jnp.stack(outs), axis=0)
    return g


def _gaussian_blur(g, sigma_cells, radius):
    d = jnp.arange(-radius, radius + 1, dtype=g.dtype)
    k = jnp.exp(-0.5 * (d / jnp.maximum(sigma_cells, 1e-3)) ** 2)
    k = k / k.sum()
    for axis in (0, 1):
        p = jnp.pad(g, [(radius, radius) if a == axis else (0, 0) for a in range(2)], mode="edge")
        n = g.shape[axis]
        g = sum(k[i] * jax.lax.slice_in_dim(p, i, i + n, axis=axis) for i in range(2 * radius + 1))
    return g


def scene_geometry(model: smpl.BodyModel, scene: dict, cover: jax.Array, cfg: SceneConfig = SceneConfig()) -> dict:
    """The triangle geometry of a scene in the table frame.

    Returns a dict: `vertices [N, 3]` (body, then pillow grid, then cover grid),
    `faces [M, 3]` (static), `material [M]`, `draw [M]` bool, `body_vertices [V, 3]`,
    `joints [J, 3]`, `keypoints [K, 3]`, `pillow [Px, Pz]` and `cover_height [Cx, Cz]`
    height fields, and the counts `num_body_faces` etc. (static ints).
    """
    g = _grids(cfg)
    out = smpl.forward(model, scene["betas"], scene["pose"], scene["transl"])
    v, joints = out.vertices, out.joints
    kp = smpl.keypoints(model, out)
    # pillow: a soft bump under the head, lowered to the body's lower envelope
    head = joints[_J["Head"]]
    pcx, pcz = scene["pillow_dx"], head[2] - 0.02
    px, pz = jnp.asarray(g.pillow_x) + pcx, jnp.asarray(g.pillow_z) + pcz
    ux = jnp.asarray(g.pillow_x) / (cfg.pillow_size[0] / 2)
    uz = jnp.asarray(g.pillow_z) / (cfg.pillow_size[1] / 2)
    bump = scene["pillow_height"] * jnp.clip(1 - ux[:, None] ** 4, 0, 1) ** 2 * jnp.clip(1 - uz[None, :] ** 4, 0, 1) ** 2
    lower = _scatter_grid(g.pillow_x + 0.0, g.pillow_z + 0.0, v[:, [0, 2]] - jnp.stack([pcx, pcz]), v[:, 1], "min")
    lower = _filter3(lower, jnp.min) - 0.002
    pillow = jnp.maximum(jnp.minimum(bump, lower), 0.0)
    pv = jnp.stack(jnp.broadcast_arrays(px[:, None], pillow, pz[None, :]), -1).reshape(-1, 3)
    # cover: height field over the mattress
    cx, cz = jnp.asarray(g.cover_x), jnp.asarray(g.cover_z)
    c = jnp.clip(cover - 1, 0, 1)  # 0 sheet, 1 blanket
    thick = jnp.asarray(cfg.thickness)[c]
    upper = _scatter_grid(g.cover_x, g.cover_z, v[:, [0, 2]], v[:, 1], "max")
    edge = jnp.maximum(jnp.abs(cx) - MATTRESS["x"][1], 0.0)
    endz = jnp.maximum(MATTRESS["z"][0] - cz, 0.0)
    base = -3.0 * (edge[:, None] + endz[None, :])  # falls over the mattress sides
    env = jnp.maximum(_filter3(jnp.maximum(upper, 0.0), jnp.max), 0.0)
    env = jnp.maximum(env, base)
    drape = _parabolic_dilation(jnp.maximum(upper, base), jnp.asarray(cfg.drape)[c], cfg.cover_cell, 8)
    smooth = _gaussian_blur(jnp.maximum(drape, base), jnp.asarray(cfg.smooth_cells)[c], 6)
    fx, fz = scene["fold_freq"][:, 0], scene["fold_freq"][:, 1]
    waves = jnp.sin(cx[:, None, None] * fx + cz[None, :, None] * fz + scene["fold_phase"]).mean(-1)
    fold = jnp.asarray(cfg.folds)[c] * (0.5 + 0.5 * waves)  # >= 0
    height = jnp.maximum(smooth, env) + thick + fold
    # where the cover ends along the table
    cut_joint = jnp.stack([joints[_J["Pelvis"], 2] - 0.02, joints[_J["Spine2"], 2],
                           joints[_J["Neck"], 2] + 0.04])[scene["coverage"]]
    # the head is towards -Z: the cover spans z >= cut (feet side)
    cut = cut_joint + scene["cover_cut_jitter"] + scene["cover_cut_slant"] * cx
    cvert = jnp.stack(jnp.broadcast_arrays(cx[:, None], height, cz[None, :]), -1).reshape(-1, 3)
    node_in = (cz[None, :] >= cut[:, None]).reshape(-1)
    cf = g.cover_faces
    cover_draw = jnp.all(node_in[cf], axis=1) & (cover > 0)
    mat_b, forearm, maskr = body_materials(model)
    mat_body = jnp.where(scene["long_sleeves"] & forearm, _M["gown"], mat_b)
    mat_body = jnp.where(scene["mask_on"] & maskr, _M["mask"], mat_body)
    nv, npv = v.shape[0], pv.shape[0]
    faces = np.concatenate([np.asarray(model.faces, np.int32), g.pillow_faces + nv, cf + nv + npv])
    material = jnp.concatenate([mat_body, jnp.full(len(g.pillow_faces), _M["pillow"]),
                                jnp.full(len(cf), _M["cover"])]).astype(jnp.int32)
    draw = jnp.concatenate([jnp.ones(len(mat_b) + len(g.pillow_faces), bool), cover_draw])
    return dict(vertices=jnp.concatenate([v, pv, cvert]), faces=faces, material=material, draw=draw,
                body_vertices=v, joints=joints, keypoints=kp, pillow=pillow, cover_height=height,
                cover_mask=node_in.reshape(len(g.cover_x), len(g.cover_z)) & (cover > 0),
                num_body_faces=len(mat_b), grids=g)


# ---------------------------------------------------------------- analytic room

def _room(origin, dirs, floor_y=FLOOR_Y, room_half=(1.6, 2.6)):
    """Ray casting of the floor, walls, mattress and bed frame. origin [3] and dirs
    [H, W, 3] in the table frame (dirs scaled so that t = camera depth); the floor at
    `floor_y`, the walls at x = +-room_half[0], z = +-room_half[1].
    Returns (t [H, W], normal [H, W, 3], material [H, W])."""
    big = jnp.float32(1e9)
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    inv = [1.0 / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9) for d in (dx, dy, dz)]
    best = jnp.full(dx.shape, big)
    axis_n = jnp.zeros(dx.shape, jnp.int32)  # normal = sign * e_axis
    sign_n = jnp.ones(dx.shape)
    mat = jnp.zeros(dx.shape, jnp.int32)

    def take(t, axis, sign, m, best, axis_n, sign_n, mat):
        better = t < best
        return (jnp.where(better, t, best), jnp.where(better, axis, axis_n), jnp.where(better, sign, sign_n),
                jnp.where(better, m, mat))

    state = (best, axis_n, sign_n, mat)
    wx, wz = room_half
    planes = ((1, floor_y, 1.0, _M["floor"]), (0, wx, -1.0, _M["wall"]), (0, -wx, 1.0, _M["wall"]),
              (2, wz, -1.0, _M["wall"]), (2, -wz, 1.0, _M["wall"]))
    for axis, val, sign, m in planes:
        t = (val - origin[axis]) * inv[axis]
        hit = (t > 0) & (dirs[..., axis] * sign < 0)
        state = take(jnp.where(hit, t, big), axis, sign, m, *state)
    for b, m in ((MATTRESS, _M["mattress"]), (FRAME, _M["frame"])):
        bounds = (b["x"], b["y"], b["z"])
        tn = jnp.full(dx.shape, -big)
        tf = jnp.full(dx.shape, big)
        ax = jnp.zeros(dx.shape, jnp.int32)
        for a in range(3):
            t0 = (bounds[a][0] - origin[a]) * inv[a]
            t1 = (bounds[a][1] - origin[a]) * inv[a]
            lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
            ax = jnp.where(lo > tn, a, ax)
            tn, tf = jnp.maximum(tn, lo), jnp.minimum(tf, hi)
        d_ax = jnp.where(ax == 0, dx, jnp.where(ax == 1, dy, dz))
        hit = (tn <= tf) & (tn > 0)
        state = take(jnp.where(hit, tn, big), ax, -jnp.sign(d_ax), m, *state)
    best, axis_n, sign_n, mat = state
    normal = jnp.stack([jnp.where(axis_n == a, sign_n, 0.0) for a in range(3)], -1)
    return best, normal, mat


# ---------------------------------------------------------------- rendering

def _vertex_normals(v, faces):
    fn = jnp.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = jnp.zeros_like(v).at[faces.reshape(-1)].add(jnp.repeat(fn, 3, axis=0))
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _view(geo, normals_v, R, t, K, size, raster, cfg):
    """Depth [H, W], normal (table frame) [H, W, 3], material [H, W], points [H, W, 3],
    body mask, overflow."""
    W, H = size
    vc = geo["vertices"] @ R.T + t
    r = render.rasterize(vc, geo["faces"], K, (H, W), face_mask=geo["draw"], tile=raster[0], max_tiles=raster[1])
    rays_c = render.pixel_rays(K, (H, W))
    origin = -R.T @ t
    dirs = rays_c @ R  # table frame (R^T applied to each row)
    t_room, n_room, m_room = _room(origin, dirs, cfg.floor_y, cfg.room_half)
    tri = r["mask"] & (r["depth"] < t_room)
    depth = jnp.where(tri, r["depth"], t_room)
    n_tri = render.interpolate(normals_v, geo["faces"], r["face"], r["bary"])
    normal = jnp.where(tri[..., None], n_tri, n_room)
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    mat = jnp.where(tri, geo["material"][jnp.maximum(r["face"], 0)], m_room)
    pts = origin + dirs * depth[..., None]
    body = tri & (r["face"] < geo["num_body_faces"])
    return dict(depth=depth, normal=normal, material=mat, points=pts, body=body, face=r["face"],
                overflow=r["overflow"], blocks=r["blocks"])


def _stripes(p, period, angle):
    """Soft stripes in [0, 1] across the table plane (a clipped triangle wave)."""
    u = (p[..., 0] * jnp.cos(angle) + p[..., 2] * jnp.sin(angle)) / period
    tri = jnp.abs(u - jnp.floor(u) - 0.5) * 4 - 1  # in [-1, 1]
    return jnp.clip(0.5 + 2.0 * tri, 0.0, 1.0)


def _albedo(v, scene, cover):
    """Linear RGB albedo [H, W, 3] from per-pixel material and table-frame position."""
    p, mat = v["points"], v["material"]
    c = jnp.clip(cover - 1, 0, 1)
    pat_kind, period, angle = scene["pattern"][c], scene["pattern_period"][c], scene["pattern_angle"][c]
    st1 = _stripes(p, period, angle)
    st2 = _stripes(p, period, angle + np.pi / 2)
    pattern = jnp.where(pat_kind == 0, 0.0, jnp.where(pat_kind == 1, st1, st1 * st2 + (1 - st1) * (1 - st2)))
    ca = jnp.where(c == 0, scene["sheet_a"], scene["blanket_a"])
    cb = jnp.where(c == 0, scene["sheet_b"], scene["blanket_b"])
    palette = jnp.stack([jnp.zeros(3), scene["floor"], scene["wall"], jnp.array([0.25, 0.25, 0.28]),
                         scene["mattress"], jnp.array([0.92, 0.92, 0.9]), ca, scene["skin"], scene["gown"],
                         scene["pants"], scene["hair"], jnp.array([0.45, 0.65, 0.85])])
    out = palette[mat]
    is_cover = (mat == _M["cover"])[..., None]
    out = jnp.where(is_cover, ca + pattern[..., None] * (cb - ca), out)
    grout = (jnp.mod(p[..., 0], 0.5) < 0.01) | (jnp.mod(p[..., 2], 0.5) < 0.01)
    return jnp.where(((mat == _M["floor"]) & grout)[..., None], out * 0.85, out)


def _keypoint_occlusion(geo, R, t, num_body_faces, parents_allowed):
    """Self-occlusion of each keypoint in a camera: some body face that belongs to
    another part lies in front of it along its ray. [K] bool."""
    v = geo["body_vertices"] @ R.T + t
    f = jnp.asarray(geo["faces"][:num_body_faces])
    kp = geo["keypoints"] @ R.T + t
    uv = kp[:, :2] / kp[:, 2:]  # normalised image coordinates (K irrelevant for the test)
    tri = v[f]  # [F, 3, 3]
    tuv = tri[..., :2] / tri[..., 2:]
    a, b, c = tuv[:, 0], tuv[:, 1], tuv[:, 2]

    def cross2(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    area = cross2(a, b, c)
    P = uv[:, None, :]
    l0 = cross2(b, c, P) / area
    l1 = cross2(c, a, P) / area
    l2 = 1 - l0 - l1
    inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0) & (jnp.abs(area) > 1e-12)
    rz = l0 / tri[:, 0, 2] + l1 / tri[:, 1, 2] + l2 / tri[:, 2, 2]
    depth = 1.0 / jnp.maximum(rz, 1e-6)
    in_front = inside & (depth < kp[:, 2:3] - 0.01)
    other = ~parents_allowed  # [K, F] static
    return jnp.any(in_front & other, axis=1)


def _allowed_faces(model: smpl.BodyModel) -> jax.Array:
    """[K, F] bool: body faces that belong to each keypoint's own limb (never occluders)."""
    kp_joint = ["R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow", "R_Shoulder",
                "L_Shoulder", "L_Elbow", "L_Wrist", "Neck", "Head"]
    parents = model.parents
    children = {j: [c for c in range(len(parents)) if parents[c] == j] for j in range(len(parents))}
    dom = jnp.argmax(jnp.asarray(model.lbs_weights), 1)[np.asarray(model.faces)[:, 0]]
    rows = []
    for name in kp_joint:
        j = _J[name]
        allowed = {j, parents[j], *children[j]}
        if name == "Neck":
            allowed |= {_J[n] for n in ("Spine3", "Spine2", "L_Collar", "R_Collar", "Head")}
        if name in ("R_Hip", "L_Hip"):
            allowed |= {_J["Pelvis"], _J["Spine1"]}
        if name in ("R_Shoulder", "L_Shoulder"):
            allowed |= {_J["Spine3"], _J["Spine2"]}
        if name in ("R_Wrist", "L_Wrist"):
            allowed |= set(children[children[j][0]]) if children[j] else set()
        rows.append(jnp.isin(dom, jnp.array(sorted(a for a in allowed if a >= 0))))
    return jnp.stack(rows)


def _sensor(key, depth, cfg: SceneConfig):
    """Depth sensor model: noise ~ z^2, 1 mm quantization, missing pixels at
    discontinuities and random dropouts. depth [H, W] metres -> uint16 mm."""
    k1, k2, k3 = jax.random.split(key, 3)
    z = depth + jax.random.normal(k1, depth.shape) * cfg.depth_noise * depth ** 2
    p = jnp.pad(depth, 1, mode="edge")
    H, W = depth.shape
    jump = jnp.max(jnp.stack([jnp.abs(p[1 + a:1 + a + H, 1 + b:1 + b + W] - depth)
                              for a, b in ((-1, 0), (1, 0), (0, -1), (0, 1))]), 0)
    drop = (jump > cfg.edge_jump) & (jax.random.uniform(k2, depth.shape) < cfg.edge_drop_prob)
    drop |= jax.random.uniform(k3, depth.shape) < cfg.dropout_prob
    mm = jnp.clip(jnp.round(z * 1000.0), 0, 65535)
    return jnp.where(drop | (depth <= 0), 0, mm).astype(jnp.uint16)


def _shade(key, v, scene, cover, cfg):
    alb = _albedo(v, scene, cover)
    light = scene["light"] / jnp.linalg.norm(scene["light"])
    lam = jnp.clip(jnp.einsum("hwc,c->hw", v["normal"], light), 0.0, 1.0)
    # cover folds and body contours show through shading; a little distance falloff
    img = alb * (cfg.ambient + (1.0 - cfg.ambient) * lam)[..., None]
    # sensor noise on the luminance, uniform with the given sigma
    lum = jax.random.uniform(key, img.shape[:2], minval=-1.0, maxval=1.0)[..., None]
    img = img * (1 + np.sqrt(3) * cfg.color_noise * lum)
    srgb = jnp.sqrt(jnp.clip(img, 0.0, 1.0))  # gamma 2
    return jnp.round(srgb * 255).astype(jnp.uint8)


def render_scene(key: jax.Array, model: smpl.BodyModel, scene: dict, cover: jax.Array,
                 cfg: SceneConfig = SceneConfig()) -> dict:
    """Render one RGB-D frame of `scene` under `cover` (0 uncover, 1 cover1, 2 cover2).

    Returns a dict: `rgb [Hr, Wr, 3]` uint8, `depth_mm [Hd, Wd]` uint16 (sensor model),
    `depth [Hd, Wd]` float metres (clean), `normal [Hd, Wd, 3]` (table frame),
    `material [Hd, Wd]` int (index into MATERIALS), `silhouette [Hd, Wd]` (body,
    whether covered or not: from a body-only z-test), `keypoints3d [K, 3]`
    (table frame), `kp_depth [K, 2]`, `kp_rgb [K, 2]` (pixels, 0-based centres),
    `occluded [K]` (self-occluded in the depth camera), `overflow` (rasterizer,
    must be 0), and the scene's own entries.
    """
    kd, kr, kn = jax.random.split(key, 3)
    geo = scene_geometry(model, scene, cover, cfg)
    nv = _vertex_normals(geo["vertices"], jnp.asarray(geo["faces"]))
    Kd, Kr = jnp.asarray(cfg.depth_K), jnp.asarray(cfg.rgb_K)
    dv = _view(geo, nv, scene["depth_R"], scene["depth_t"], Kd, cfg.depth_size, cfg.depth_raster, cfg)
    rv = _view(geo, nv, scene["rgb_R"], scene["rgb_t"], Kr, cfg.rgb_size, cfg.rgb_raster, cfg)
    kp = geo["keypoints"]

    def proj(K, R, t):
        c = kp @ R.T + t
        return (c[:, :2] / c[:, 2:]) * jnp.stack([K[0, 0], K[1, 1]]) + jnp.stack([K[0, 2], K[1, 2]])

    allowed = _allowed_faces(model)
    occ = _keypoint_occlusion(geo, scene["depth_R"], scene["depth_t"], geo["num_body_faces"], allowed)
    return dict(
        rgb=_shade(kr, rv, scene, cover, cfg), depth_mm=_sensor(kd, dv["depth"], cfg), depth=dv["depth"],
        normal=dv["normal"], material=dv["material"], body=dv["body"], keypoints3d=kp,
        joints3d=geo["joints"], kp_depth=proj(Kd, scene["depth_R"], scene["depth_t"]),
        kp_rgb=proj(Kr, scene["rgb_R"], scene["rgb_t"]), occluded=occ,
        overflow=dv["overflow"] + rv["overflow"], blocks=jnp.stack([dv["blocks"], rv["blocks"]]),
        cover=jnp.asarray(cover, jnp.int32))


def empty_table(scene: dict) -> dict:
    """The same scene with nobody on the table: the body is moved 10 m under the floor (the
    floor hides it; the pillow keeps its own shape), for a table calibration frame with the
    scene's cameras. Render it uncovered."""
    out = dict(scene)
    out["transl"] = jnp.asarray(scene["transl"]).at[..., 1].add(-10.0)
    return out


@partial(jax.jit, static_argnums=(4,))
def _render_batch(keys, model, scenes, covers, cfg):
    return jax.vmap(render_scene, in_axes=(0, None, 0, 0, None))(keys, model, scenes, covers, cfg)


def render_scenes(key: jax.Array, model: smpl.BodyModel, scenes: dict, covers: jax.Array,
                  cfg: SceneConfig = SceneConfig()) -> dict:
    """`render_scene` over a batch: `scenes` with a leading axis B, `covers [B]`; jitted."""
    covers = jnp.asarray(covers, jnp.int32)
    b = covers.shape[0]
    if any(jnp.shape(x)[:1] != (b,) for x in jax.tree_util.tree_leaves(scenes)):
        raise ValueError(f"render_scenes: every scene entry needs a leading batch axis of {b} (covers [B])")
    bad = [k for k, x in scenes.items() if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
           and not bool(jnp.all(jnp.isfinite(x)))]
    if bad:
        raise ValueError(f"render_scenes: scene entries {bad} contain NaN or Inf")
    if covers.ndim != 1 or bool(jnp.any((covers < 0) | (covers > 2))):
        raise ValueError(f"covers must be 0 (uncover), 1 (cover1) or 2 (cover2), got {np.asarray(covers)}")
    out = _render_batch(jax.random.split(key, b), model, scenes, covers, cfg)
    if int(jnp.max(out["overflow"])) > 0:
        raise RuntimeError(f"rasterizer overflow: {int(jnp.max(out['overflow']))} blocks over the "
                           f"budget; raise max_tiles in SceneConfig.depth_raster / rgb_raster")
    return out
