"""Synthetic RGB-D patient scenes, SLP-like: a patient on a mattress under an optional cover.

Letters: V body vertices, F body faces, K = 14 keypoints, J = 24 joints,
H x W image (depth 512 x 424, RGB 1024 x 576, as SLP), B batch.

Frames (metres). The *table frame* is `data_synth.poses`': Y up, the
mattress top is y = 0 (without a mattress, the table top), the long axis along Z with
the head towards -Z, the mattress centred. Its size, the bed frame under it, the floor
below and the walls around are a scene's own (`SceneConfig` ranges; danaLab's mattress
spans x in [-0.45, 0.45], z in [-0.975, 0.975] and is 0.14 m thick, the floor 0.75 m
below). Cameras follow OpenCV (x right, y down, z forward): `x_cam = R @ x_table + t`.
The depth camera hangs 1.4-3.0 m above the mattress looking down (image up = head
end, turned by a yaw), its intrinsics drawn per subject; the RGB camera sits beside it
(`rgb_baseline` along the depth camera's x axis), as on SLP's rig.

Randomised (`SceneConfig()`, the training domain): the bed (mattress size, thickness,
colour, present or not; the frame), the pillow (present or not, size, place), the room
(floor distance, walls), the cameras (height, tilt, yaw, focal length, principal point),
one to three tinted lights and the ambient level, the bodies' looks (skin tone, clothing
colours and patterns, plain untextured bodies), the covers' patterns, the depth sensor
(noise growing with distance, quantisation, missing and flying pixels at edges, holes at
grazing angles, dropouts) and the RGB (blur, noise, gamma, white balance, JPEG).
`LAB_CONFIGS` holds the fixed labs.

A scene is made in two steps:

    subject = sample_subject(key, model, cfg)              # betas and looks
    scene = sample_scene(key, model, cfg, subject)         # pose, placement, cameras, cover
    frame = render_scene(key, model, scene, cover, cfg)    # cover: 0 uncover, 1 cover1, 2 cover2

`render_scene` is jittable and vmappable (over scenes, covers and keys);
`render_scenes` is its jitted vmap. The body rests on the mattress (its
lowest vertex `sink` below the top, 0-5 mm; the pose is drawn until the trunk
rests too: `SceneConfig.pose_tries`, `data_synth.support`) with the head on a pillow whose
top follows the body's lower envelope. The cover is a height field over the
mattress: the body's upper envelope (3 x 3 max-filtered so that no body
point between grid nodes pokes through), draped with a parabolic fall-off,
smoothed, thickened and folded, never below the body; it ends at the hips
(half), the chest (three-quarter) or the neck (full).
"""

from __future__ import annotations

import dataclasses
from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth import render, slp_layout
from data_synth.poses import LYING, sample_pose
from data_synth.support import dominant_joint, vertex_support_gap
from data_synth.rng import Draws
from smpl.ops import materialise
from smpl.rotations import axis_angle_to_matrix

__all__ = ["COVERS", "COVERAGE", "MATERIALS", "surface_labels", "LAB_CONFIGS", "RIG_KEYS", "SceneConfig", "lab_config", "bed_of", "sample_subject", "sample_scene", "sample_scenes",
           "render_scene", "render_scenes", "empty_table", "scene_geometry", "body_materials", "plane_homography"]

COVERS = slp_layout.COVERS  # defined once, with the SLP layout
COVERAGE = ("half", "three_quarter", "full")
MATERIALS = ("none", "floor", "wall", "frame", "mattress", "pillow", "cover", "skin", "gown", "pants", "hair",
             "mask")
_M = {n: i for i, n in enumerate(MATERIALS)}
_J = {n: i for i, n in enumerate(smpl.SMPL_JOINT_NAMES)}

_BODY_MATERIALS = np.array([_M[n] for n in ("skin", "gown", "pants", "hair", "mask")])


def surface_labels(material: jax.Array) -> jax.Array:
    """`material [...]` (indices into MATERIALS) -> `[...]` uint8 indices into
    `slp_layout.SURFACES`: 1 the patient (skin, clothes, hair, mask), 2 a cover, 0 the rest."""
    m = jnp.asarray(material)
    body = jnp.isin(m, jnp.asarray(_BODY_MATERIALS))
    return jnp.where(body, 1, jnp.where(m == _M["cover"], 2, 0)).astype(jnp.uint8)


FRAME_END = 0.025  # the bed frame's half length beyond the mattress's, metres


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything a scene is made of. Each factor is a range: `(lo, hi)` drawn uniformly,
    `+- x` drawn in `[-x, x]`, or a probability. The defaults are the randomised training
    domain; `LAB_CONFIGS` holds the fixed labs (danaLab, simLab) and the held-out one.

    Per subject (one rig, as SLP's: `RIG_KEYS`): the cameras and their intrinsics, the bed,
    the room and the depth sensor. Per frame: the pose, the pillow, the cover, the light and
    the RGB camera's processing."""

    # cameras: (fx, fy), (cx, cy) at `ref_height`; (width, height) px
    depth_focal: tuple = (slp_layout.DEPTH_FOCAL, slp_layout.DEPTH_FOCAL)  # SLP's depth camera
    depth_principal: tuple = slp_layout.DEPTH_PRINCIPAL
    depth_size: tuple = slp_layout.DEPTH_SIZE
    rgb_focal: tuple = (700.0, 700.0)
    rgb_principal: tuple = (287.5, 511.5)
    rgb_size: tuple = (576, 1024)
    cam_height: tuple = (1.4, 3.0)  # depth camera above the mattress top, metres
    ref_height: float = 2.1  # the height the focal lengths above are given at
    focal_height_power: float = 0.5  # focal = focal * (height / ref_height) ** power * U(focal_scale)
    focal_scale: tuple = (0.9, 1.1)
    principal_shift: float = 12.0  # +- px on each axis
    cam_shift: float = 0.1  # +- metres of the camera over the table centre
    max_tilt: float = 0.08  # +- radians about each camera axis
    max_yaw: float = 0.2  # +- radians about the table's vertical (the patient turned in the image)
    rgb_baseline: float = 0.025  # metres along the depth camera's x (parallax of joints 0.6 m above the mattress < 2 px)
    rgb_max_rot: float = 0.01  # radians of relative rotation
    # patient
    betas_sigma: float = 1.0
    lying_probs: tuple = (0.6, 0.15, 0.15, 0.1)
    max_sink: float = 0.005  # lowest body vertex below the mattress top, metres
    # the pose is drawn up to `pose_tries` times (its lying class kept) until the trunk rests: its support gap
    # (data_synth.support) within `max_support_gap` of its class (LYING order: supine, lateral, lateral, prone;
    # a lateral body rests partly on the shoulder); else the draw with the smallest gap. 1: the first draw
    pose_tries: int = 8
    max_support_gap: tuple = (0.03, 0.08, 0.08, 0.05)  # metres
    body_shift: tuple = (0.06, 0.05)  # +- metres (x across, z along)
    head_from_end: tuple = (0.2, 0.32)  # metres from the mattress's head end to the head joint
    skin_tone: tuple = (0.0, 1.0)  # 0 light ... 1 dark (the albedo between two skin colours)
    gown_colour: tuple = (0.1, 0.85)  # (lo, hi) of each linear-RGB channel
    pants_colour: tuple = (0.05, 0.6)
    clothing_pattern_prob: float = 0.4  # stripes or checks on the gown and pants
    plain_body_prob: float = 0.1  # the whole body one untextured grey
    mask_prob: float = 0.2  # face mask
    # bed: a mattress (or none: the patient on the table top) on a frame
    mattress_prob: float = 0.9
    mattress_half_width: tuple = (0.36, 0.5)
    mattress_half_length: tuple = (0.9, 1.05)
    mattress_thickness: tuple = (0.06, 0.2)
    frame_margin: tuple = (0.0, 0.08)  # the frame's half width beyond the mattress
    frame_thickness: tuple = (0.04, 0.15)
    # pillow (a height field under the head)
    pillow_prob: float = 0.8
    pillow_width: tuple = (0.4, 0.7)  # x, metres
    pillow_depth: tuple = (0.3, 0.5)  # z, metres
    pillow_height: tuple = (0.03, 0.12)
    pillow_shift: tuple = (0.06, 0.05)  # +- metres (x, z) of its centre
    pillow_cell: float = 0.015
    # cover (a height field over the mattress, overhanging its sides)
    cover_cell: float = 0.02
    cover_overhang: float = 0.06
    coverage_probs: tuple = (0.15, 0.25, 0.6)  # half, three-quarter, full
    thickness: tuple = (0.003, 0.025)  # cover1 sheet, cover2 blanket
    drape: tuple = (12.0, 6.0)  # parabolic fall-off (1/m) beside the body: sheet, blanket
    smooth_cells: tuple = (1.0, 2.5)  # Gaussian smoothing (grid cells)
    folds: tuple = (0.008, 0.015)  # fold amplitude, metres
    # room
    floor_drop: tuple = (0.5, 1.1)  # the floor this far below the mattress top, metres
    room_half: tuple = ((1.4, 2.6), (2.2, 3.6))  # walls at x = +-, z = +- (each a range)
    floor_colour: tuple = (0.1, 0.85)  # (lo, hi) of each linear-RGB channel
    wall_colour: tuple = (0.2, 0.9)
    mattress_colour: tuple = (0.1, 0.95)
    frame_colour: tuple = (0.1, 0.6)
    pillow_colour: tuple = (0.6, 0.95)
    sheet_colour: tuple = ((0.3, 0.95), (0.1, 0.9))  # the two pattern colours of cover1
    blanket_colour: tuple = ((0.05, 0.8), (0.05, 0.8))  # and of cover2
    # light: shading = ambient + (1 - ambient) * mean over the lights of tint * max(n . l, 0)
    num_lights: tuple = (1, 3)  # (lo, hi), inclusive
    light_xy: float = 1.0  # light direction (a, b, 1) in the table frame, a, b ~ U(-light_xy, light_xy)
    light_tint: float = 0.15  # +- of each channel of a light's colour around white
    ambient: tuple = (0.15, 0.55)
    # depth sensor
    depth_noise: tuple = (0.0003, 0.002)  # sigma = depth_noise * z^2 (metres, z in metres)
    depth_quant: tuple = (0.0, 0.002)  # quantisation step at 1 m, growing with z^2 (at least 1 mm)
    edge_jump: float = 0.03  # a depth jump above this to a neighbour is a discontinuity
    edge_drop_prob: tuple = (0.2, 0.8)  # missing pixels at discontinuities
    flying_prob: tuple = (0.0, 0.4)  # flying pixels there (between the near and the far surface)
    grazing_cos: float = 0.25  # a surface seen at |cos| below this is at a grazing angle
    grazing_drop_prob: tuple = (0.0, 0.6)  # missing pixels there
    dropout_prob: tuple = (0.0, 0.01)  # missing pixels anywhere
    # RGB
    color_noise: tuple = (0.005, 0.04)
    blur_sigma: tuple = (0.0, 1.2)  # px
    gamma: tuple = (1.8, 2.4)
    white_balance: float = 0.12  # +- of each channel's gain
    jpeg_prob: float = 0.5  # JPEG-compressed by the writer (`data_synth.slp`), quality U(jpeg_quality)
    jpeg_quality: tuple = (35, 95)
    # rasterizer (tile, max_tiles) per camera (see data_synth.render)
    depth_raster: tuple = (3, 110_000)
    rgb_raster: tuple = (4, 220_000)

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"SceneConfig: {msg}")
        for name in ("coverage_probs", "lying_probs"):
            p = getattr(self, name)
            if any(x < 0 for x in p) or abs(sum(p) - 1) > 1e-6:
                bad(f"{name} must be probabilities summing to 1, got {p}")
        ranges = ("cam_height", "focal_scale", "head_from_end", "skin_tone", "gown_colour", "pants_colour",
                  "mattress_half_width", "mattress_half_length", "mattress_thickness", "frame_margin",
                  "frame_thickness", "pillow_width", "pillow_depth", "pillow_height", "floor_drop", "floor_colour",
                  "wall_colour", "mattress_colour", "frame_colour", "pillow_colour", "num_lights", "ambient",
                  "depth_noise", "depth_quant", "edge_drop_prob", "flying_prob", "grazing_drop_prob", "dropout_prob",
                  "color_noise", "blur_sigma", "gamma", "jpeg_quality", *[f"room_half[{i}]" for i in range(2)],
                  *[f"{c}[{i}]" for c in ("sheet_colour", "blanket_colour") for i in range(2)])
        for name in ranges:
            r = getattr(self, name.split("[")[0])
            r = r[int(name[-2])] if "[" in name else r
            if len(r) != 2 or not r[0] <= r[1]:
                bad(f"{name} must be a range (lo, hi) with lo <= hi, got {r}")
        if not 0 < self.cam_height[0]:
            bad(f"cam_height must be > 0, got {self.cam_height}")
        for name in ("depth_size", "rgb_size"):
            if len(getattr(self, name)) != 2 or min(getattr(self, name)) < 1:
                bad(f"{name} must be (width, height) >= 1, got {getattr(self, name)}")
        for name in ("mask_prob", "clothing_pattern_prob", "plain_body_prob", "mattress_prob", "pillow_prob",
                     "jpeg_prob"):
            if not 0 <= getattr(self, name) <= 1:
                bad(f"{name} must be a probability, got {getattr(self, name)}")
        for name in ("edge_drop_prob", "flying_prob", "grazing_drop_prob", "dropout_prob", "ambient", "skin_tone"):
            if not 0 <= getattr(self, name)[0] and getattr(self, name)[1] <= 1:
                bad(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not (isinstance(self.pose_tries, int) and self.pose_tries >= 1):
            bad(f"pose_tries must be an int >= 1, got {self.pose_tries!r}")
        if len(self.max_support_gap) != len(LYING) or min(self.max_support_gap) < 0:
            bad(f"max_support_gap must be {len(LYING)} gaps >= 0 (one per lying class: {', '.join(LYING)}), "
                f"got {self.max_support_gap}")
        if self.cover_cell <= 0 or self.pillow_cell <= 0:
            bad("cover_cell and pillow_cell must be > 0")
        if not 1 <= self.num_lights[0] <= self.num_lights[1] <= 8:
            bad(f"num_lights must be 1 <= lo <= hi <= 8, got {self.num_lights}")
        if not self.floor_drop[0] > self.mattress_thickness[1] + self.frame_thickness[1]:
            bad(f"floor_drop must put the floor below the bed frame ({self.mattress_thickness[1]} + "
                f"{self.frame_thickness[1]} m under the mattress top), got {self.floor_drop}")
        bed_x = self.mattress_half_width[1] + self.frame_margin[1]
        bed_z = self.mattress_half_length[1] + FRAME_END
        if not (self.room_half[0][0] > bed_x and self.room_half[1][0] > bed_z):
            bad(f"room_half must put the walls outside the bed (x > {bed_x}, z > {bed_z} m), got {self.room_half}")
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            bad(f"jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")

    @property
    def depth_K(self) -> np.ndarray:
        """The depth camera's K at `ref_height` with no focal scale or principal shift."""
        return _intrinsics(self.depth_focal, self.depth_principal)

    @property
    def rgb_K(self) -> np.ndarray:
        return _intrinsics(self.rgb_focal, self.rgb_principal)


def _fixed(v):
    return (v, v)


# danaLab: the SLP-like lab, fixed (every range one value but the poses, bodies, covers and
# colours); the domain the v1 weights were trained on, kept for comparison.
_DANA = dict(
    cam_height=(2.0, 2.2), focal_height_power=0.0, focal_scale=_fixed(1.0), principal_shift=0.0, cam_shift=0.05,
    max_tilt=0.04, max_yaw=0.0, head_from_end=_fixed(0.255), clothing_pattern_prob=0.0, plain_body_prob=0.0,
    mattress_prob=1.0, mattress_half_width=_fixed(0.45), mattress_half_length=_fixed(0.975),
    mattress_thickness=_fixed(0.14), frame_margin=_fixed(0.03), frame_thickness=_fixed(0.1), pillow_prob=1.0,
    pillow_width=_fixed(0.6), pillow_depth=_fixed(0.4), pillow_height=(0.05, 0.1), pillow_shift=(0.04, 0.0),
    floor_drop=_fixed(0.75), room_half=(_fixed(1.6), _fixed(2.6)), floor_colour=(0.2, 0.6), wall_colour=(0.5, 0.85),
    mattress_colour=(0.5, 0.9), frame_colour=(0.25, 0.28), pillow_colour=(0.9, 0.92),
    sheet_colour=((0.55, 0.95), (0.3, 0.9)), blanket_colour=((0.05, 0.7), (0.05, 0.7)), num_lights=(1, 1),
    light_xy=0.5, light_tint=0.0, ambient=_fixed(0.35), depth_noise=_fixed(0.0005), depth_quant=_fixed(0.0),
    edge_drop_prob=_fixed(0.5), flying_prob=_fixed(0.0), grazing_drop_prob=_fixed(0.0), dropout_prob=_fixed(0.002),
    color_noise=_fixed(0.015), blur_sigma=_fixed(0.0), gamma=_fixed(2.0), white_balance=0.0, jpeg_prob=0.0)

# The labs `patient-jax synth-slp --lab` renders. danaLab is fixed and SLP-like; simLab stands
# in for the paper's cross-domain (CT room) data, test only: a higher bed in a bigger room, the
# camera further up, other colours and light, thicker and looser covers. heldoutLab is the
# held-out domain, for evaluation only: its camera height, bed, room, light and appearance lie
# outside the training ranges (`SceneConfig()`), and nothing is trained or tuned on it.
LAB_CONFIGS = {
    "danaLab": SceneConfig(**_DANA),
    "simLab": SceneConfig(**{**_DANA, **dict(
        cam_height=(2.4, 2.6), cam_shift=0.1, max_tilt=0.06, floor_drop=_fixed(0.95),
        room_half=(_fixed(2.2), _fixed(3.4)), floor_colour=(0.5, 0.8), wall_colour=(0.2, 0.45),
        mattress_colour=(0.15, 0.4), sheet_colour=((0.2, 0.5), (0.1, 0.4)), blanket_colour=((0.5, 0.9), (0.4, 0.8)),
        light_xy=1.0, ambient=_fixed(0.2), thickness=(0.006, 0.035), drape=(8.0, 4.0), folds=(0.012, 0.025))}),
    "heldoutLab": SceneConfig(**{**_DANA, **dict(
        cam_height=(3.15, 3.3), focal_height_power=0.5, focal_scale=(1.15, 1.2), max_yaw=0.1,
        mattress_half_width=_fixed(0.33), mattress_half_length=_fixed(1.08), mattress_thickness=_fixed(0.23),
        frame_thickness=_fixed(0.17), floor_drop=_fixed(1.2), room_half=(_fixed(3.0), _fixed(4.0)),
        floor_colour=(0.88, 0.95), wall_colour=(0.05, 0.15), mattress_colour=(0.02, 0.07), frame_colour=(0.7, 0.8),
        pillow_colour=(0.35, 0.45), pillow_height=_fixed(0.14), gown_colour=(0.9, 0.97),
        sheet_colour=((0.97, 1.0), (0.96, 1.0)), blanket_colour=((0.85, 0.95), (0.82, 0.9)), num_lights=(4, 4),
        light_xy=1.2, light_tint=0.3, ambient=(0.08, 0.1), depth_noise=_fixed(0.0025), color_noise=_fixed(0.05))}),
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
    pw, pd = cfg.pillow_width[1], cfg.pillow_depth[1]  # the largest pillow's grid
    px = np.arange(-pw / 2, pw / 2 + 1e-9, cfg.pillow_cell)
    pz = np.arange(-pd / 2, pd / 2 + 1e-9, cfg.pillow_cell)
    half = cfg.mattress_half_width[1] + cfg.cover_overhang  # over the largest mattress
    cx = np.arange(-half, half + 1e-9, cfg.cover_cell)
    zh = cfg.mattress_half_length[1] + cfg.cover_overhang
    cz = np.arange(-zh, zh + 1e-9, cfg.cover_cell)
    return _Grids(px, pz, cx, cz, _grid(px, pz), _grid(cx, cz))


def _face_joints(model: smpl.BodyModel):
    """[F] each face's dominant joint: its first vertex's (`data_synth.support.dominant_joint`, in
    numpy for a concrete model)."""
    return dominant_joint(model)[np.asarray(model.faces)[:, 0]]


def body_materials(model: smpl.BodyModel) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Static per-face materials of a body from its rest pose and skinning weights:
    `(material [F], forearm [F] bool, face_mask_region [F] bool)`; hair on top and
    back of the head, gown over the torso and upper arms, pants on the legs, skin
    elsewhere (forearms skin or gown: the subject's sleeves)."""
    v = jnp.asarray(model.v_template)
    j = smpl.rest_joints(model, jnp.zeros((model.num_betas,)))
    f = np.asarray(model.faces)
    fd = _face_joints(model)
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

# what is fixed per subject (one rig, one bed, one room, one sensor, as SLP's): `data_synth.slp`
# gives every frame of a subject frame 1's values of these
RIG_KEYS = ("depth_R", "depth_t", "rgb_R", "rgb_t", "depth_K", "rgb_K", "mattress_size", "mattress_on", "frame_size",
            "floor_y", "room_half", "mattress", "floor", "wall", "frame", "depth_noise", "depth_quant", "edge_drop",
            "flying", "grazing_drop", "dropout")


@partial(jax.jit, static_argnames=("cfg",))  # jitted: run eagerly, every op would compile apart
def sample_subject(key: jax.Array, model: smpl.BodyModel, cfg: SceneConfig = SceneConfig()) -> dict:
    """Betas and looks of one subject: `betas [S]`, colours (linear RGB) of skin, hair, gown,
    pants, `long_sleeves`, the clothing's pattern (`cloth_pattern`: 0 plain, 1 stripes,
    2 checks; `cloth_period`, `cloth_angle`) and `plain_body` (one grey `plain_colour`)."""
    d = Draws(key, model.num_betas + 20)  # one threefry call for every draw (data_synth.rng)
    betas = cfg.betas_sigma * d.normal((model.num_betas,))
    light, dark = jnp.array([0.85, 0.62, 0.5]), jnp.array([0.28, 0.16, 0.1])
    skin = light + d.uniform((), *cfg.skin_tone) * (dark - light)
    hair = jnp.array([0.05, 0.04, 0.03]) + d.take() * jnp.array([0.5, 0.4, 0.25])
    gown = d.uniform((3,), *cfg.gown_colour)
    pants = d.uniform((3,), *cfg.pants_colour)
    long_sleeves = d.bernoulli(0.5)
    patterned = d.bernoulli(cfg.clothing_pattern_prob)
    kind = jnp.where(patterned, 1 + d.randint((), 0, 2), 0)
    period, angle = d.uniform((), 0.02, 0.08), d.uniform((), 0.0, np.pi)
    plain = d.bernoulli(cfg.plain_body_prob)
    grey = d.uniform((), 0.25, 0.8)
    return dict(betas=betas, skin=skin, hair=hair, gown=gown, pants=pants, long_sleeves=long_sleeves,
                cloth_pattern=kind.astype(jnp.int32), cloth_period=period, cloth_angle=angle, plain_body=plain,
                plain_colour=jnp.full((3,), grey))


def _yaw(a):
    """Rotation about the table's vertical (Y) by `a` radians."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _camera(d: Draws, cfg: SceneConfig):
    """The depth and RGB cameras: `(R, t, K)` of each (22 draws from `d`)."""
    height = d.uniform((), cfg.cam_height[0], cfg.cam_height[1])
    shift = d.uniform((2,), -cfg.cam_shift, cfg.cam_shift)
    r_down = jnp.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    tilt = d.uniform((3,), -cfg.max_tilt, cfg.max_tilt)
    R = axis_angle_to_matrix(tilt) @ r_down @ _yaw(d.uniform((), -cfg.max_yaw, cfg.max_yaw))
    centre = jnp.array([shift[0], height, shift[1]])
    t = -R @ centre
    # RGB camera beside it
    R_rel = axis_angle_to_matrix(d.uniform((3,), -cfg.rgb_max_rot, cfg.rgb_max_rot))
    R_rgb = R_rel @ R
    centre_rgb = centre + R[0] * cfg.rgb_baseline  # along the depth camera's x axis
    zoom = (height / cfg.ref_height) ** cfg.focal_height_power

    def intrinsics(focal, principal):
        f = jnp.asarray(focal, jnp.float32) * zoom * d.uniform((), *cfg.focal_scale)
        c = jnp.asarray(principal, jnp.float32) + d.uniform((2,), -cfg.principal_shift, cfg.principal_shift)
        return jnp.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])

    Kd = intrinsics(cfg.depth_focal, cfg.depth_principal)
    Kr = intrinsics(cfg.rgb_focal, cfg.rgb_principal)
    return R, t, Kd, R_rgb, -R_rgb @ centre_rgb, Kr


def _resting_pose(key: jax.Array, model: smpl.BodyModel, betas: jax.Array, cfg: SceneConfig):
    """A lying pose whose trunk rests (`SceneConfig.pose_tries`, `max_support_gap`): `(pose [J, 3],
    lying, its smpl.forward output)`. The first draw is `sample_pose(key)`'s; the others keep its
    lying class (keys `fold_in(key, i)`), so a frame whose first pose rests is the frame it was
    before. One forward pass over the draws serves both the gaps and the scene."""
    sp = sample_pose(key, lying_probs=cfg.lying_probs)
    lying = sp["lying"].astype(jnp.int32)
    if cfg.pose_tries == 1:
        return sp["pose"], lying, smpl.forward(model, betas, sp["pose"])
    same = jax.nn.one_hot(lying, len(LYING))
    more = jax.vmap(lambda i: sample_pose(jax.random.fold_in(key, i), lying_probs=same)["pose"])(
        jnp.arange(1, cfg.pose_tries))
    poses = jnp.concatenate([sp["pose"][None], more])  # [T, J, 3]
    outs = smpl.forward(model, jnp.broadcast_to(betas, (cfg.pose_tries,) + betas.shape), poses)
    gap = vertex_support_gap(model, outs.vertices)  # [T]
    ok = gap <= jnp.asarray(cfg.max_support_gap, gap.dtype)[lying]
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmin(gap))
    return poses[pick], lying, jax.tree_util.tree_map(lambda x: x[pick], outs)


@partial(jax.jit, static_argnames=("cfg",))  # jitted: run eagerly, every op would compile apart
def sample_scene(key: jax.Array, model: smpl.BodyModel, cfg: SceneConfig = SceneConfig(),
                 subject: dict | None = None, pose: jax.Array | None = None) -> dict:
    """One frame's scene: pose (sampled unless given, `[J, 3]` in the table frame), the bed,
    body placement, pillow, cameras, cover shape and colours, lighting, sensor and RGB processing.

    Returns a dict of arrays (all traced; vmappable): the subject's entries, `pose [J, 3]`,
    `transl [3]`, `lying`, `coverage` (index into COVERAGE), `mask_on`, cameras
    `depth_R, depth_t, depth_K, rgb_R, rgb_t, rgb_K`, the bed `mattress_size [3]` (half width,
    half length, thickness), `mattress_on`, `frame_size [2]` (half width, thickness),
    `floor_y`, `room_half [2]`, and appearance, light and sensor parameters.
    """
    ks = jax.random.split(key, 3)
    L = cfg.num_lights[1]
    d = Draws(ks[2], 128 + 6 * L)  # one threefry call for the scene's draws (data_synth.rng)
    if subject is None:
        subject = sample_subject(ks[0], model, cfg)
    lying = jnp.int32(-1)
    if pose is None:
        pose, lying, out = _resting_pose(ks[1], model, subject["betas"], cfg)
    else:
        if jnp.size(pose) != 72:
            raise ValueError(f"sample_scene: pose must be [24, 3] or [72] axis-angle, got shape {jnp.shape(pose)}")
        pose = jnp.asarray(pose, jnp.float32).reshape(24, 3)
        out = smpl.forward(model, subject["betas"], pose)
    v = out.vertices
    u = lambda r, shape=(): d.uniform(shape, r[0], r[1])  # noqa: E731
    # the bed
    mattress_on = d.bernoulli(cfg.mattress_prob)
    msize = jnp.stack([u(cfg.mattress_half_width), u(cfg.mattress_half_length), u(cfg.mattress_thickness)])
    fsize = jnp.stack([msize[0] + u(cfg.frame_margin), u(cfg.frame_thickness)])
    # the patient on it, the head `head_from_end` from the mattress's head end (-Z)
    sink = d.uniform((), 0.0, cfg.max_sink)
    shift = d.uniform((2,), -1.0, 1.0) * jnp.asarray(cfg.body_shift)
    head = out.joints[_J["Head"]]
    head_z = -msize[1] + u(cfg.head_from_end)
    transl = jnp.array([shift[0] - out.joints[0, 0], -jnp.min(v[:, 1]) - sink, head_z + shift[1] - head[2]])
    R, t, Kd, R_rgb, t_rgb, Kr = _camera(d, cfg)
    cov = d.choice(cfg.coverage_probs)

    def colour(lo, hi):
        return d.uniform((3,), lo, hi)

    n_lights = d.randint((), cfg.num_lights[0], cfg.num_lights[1] + 1)
    light_dir = jnp.concatenate([d.uniform((L, 2), -cfg.light_xy, cfg.light_xy), jnp.ones((L, 1))], -1)
    tint = 1.0 + d.uniform((L, 3), -cfg.light_tint, cfg.light_tint)
    scene = dict(subject)
    scene.update(
        pose=pose, transl=transl, lying=lying, sink=sink, coverage=cov.astype(jnp.int32),
        cover_cut_jitter=d.uniform((), -0.04, 0.04),
        cover_cut_slant=d.uniform((), -0.1, 0.1),
        mask_on=d.bernoulli(cfg.mask_prob),
        depth_R=R, depth_t=t, depth_K=Kd, rgb_R=R_rgb, rgb_t=t_rgb, rgb_K=Kr,
        mattress_size=msize, mattress_on=mattress_on, frame_size=fsize, floor_y=-u(cfg.floor_drop),
        room_half=jnp.stack([u(cfg.room_half[0]), u(cfg.room_half[1])]),
        pillow_on=d.bernoulli(cfg.pillow_prob),
        pillow_size=jnp.stack([u(cfg.pillow_width), u(cfg.pillow_depth)]),
        pillow_height=u(cfg.pillow_height),
        pillow_dx=d.uniform((), -cfg.pillow_shift[0], cfg.pillow_shift[0]),
        pillow_dz=d.uniform((), -cfg.pillow_shift[1], cfg.pillow_shift[1]),
        fold_freq=d.uniform((4, 2), -25.0, 25.0),
        fold_phase=d.uniform((4,), 0.0, 2 * np.pi),
        sheet_a=colour(*cfg.sheet_colour[0]), sheet_b=colour(*cfg.sheet_colour[1]),
        blanket_a=colour(*cfg.blanket_colour[0]), blanket_b=colour(*cfg.blanket_colour[1]),
        pattern=d.randint((2,), 0, 3),  # per cover: plain, stripes, checks
        pattern_period=d.uniform((2,), 0.04, 0.15),
        pattern_angle=d.uniform((2,), 0.0, np.pi),
        mattress=colour(*cfg.mattress_colour), floor=colour(*cfg.floor_colour),
        wall=colour(*cfg.wall_colour), frame=colour(*cfg.frame_colour), pillow=colour(*cfg.pillow_colour),
        lights=light_dir, light_colour=tint, light_on=jnp.arange(L) < n_lights, ambient=u(cfg.ambient),
        depth_noise=u(cfg.depth_noise), depth_quant=u(cfg.depth_quant), edge_drop=u(cfg.edge_drop_prob),
        flying=u(cfg.flying_prob), grazing_drop=u(cfg.grazing_drop_prob), dropout=u(cfg.dropout_prob),
        color_noise=u(cfg.color_noise), blur=u(cfg.blur_sigma), gamma=u(cfg.gamma),
        white_balance=1.0 + d.uniform((3,), -cfg.white_balance, cfg.white_balance),
        jpeg_quality=jnp.where(d.bernoulli(cfg.jpeg_prob), jnp.round(u(cfg.jpeg_quality)), 0.0).astype(jnp.int32),
    )
    assert d.used <= 128 + 6 * L, d.used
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
    pcx, pcz = scene["pillow_dx"], head[2] - 0.02 + scene["pillow_dz"]
    px, pz = jnp.asarray(g.pillow_x) + pcx, jnp.asarray(g.pillow_z) + pcz
    ux = jnp.asarray(g.pillow_x) / (scene["pillow_size"][0] / 2)
    uz = jnp.asarray(g.pillow_z) / (scene["pillow_size"][1] / 2)
    bump = jnp.where(scene["pillow_on"], scene["pillow_height"], 0.0) * jnp.clip(1 - ux[:, None] ** 4, 0, 1) ** 2 * jnp.clip(1 - uz[None, :] ** 4, 0, 1) ** 2
    lower = _scatter_grid(g.pillow_x + 0.0, g.pillow_z + 0.0, v[:, [0, 2]] - jnp.stack([pcx, pcz]), v[:, 1], "min")
    lower = _filter3(lower, jnp.min) - 0.002
    pillow = jnp.maximum(jnp.minimum(bump, lower), 0.0)
    pv = jnp.stack(jnp.broadcast_arrays(px[:, None], pillow, pz[None, :]), -1).reshape(-1, 3)
    # cover: height field over the mattress
    cx, cz = jnp.asarray(g.cover_x), jnp.asarray(g.cover_z)
    c = jnp.clip(cover - 1, 0, 1)  # 0 sheet, 1 blanket
    thick = jnp.asarray(cfg.thickness)[c]
    upper = _scatter_grid(g.cover_x, g.cover_z, v[:, [0, 2]], v[:, 1], "max")
    hx, hz = scene["mattress_size"][0], scene["mattress_size"][1]
    edge = jnp.maximum(jnp.abs(cx) - hx, 0.0)
    endz = jnp.maximum(jnp.abs(cz) - hz, 0.0)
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

def bed_of(scene: dict) -> dict:
    """The boxes `_room` casts rays at, from a scene's bed entries: `mattress (lo [3], hi [3])`
    (empty without a mattress), `frame (lo, hi)` under it, `floor_y`, `room_half [2]`."""
    hx, hz, th = scene["mattress_size"][0], scene["mattress_size"][1], scene["mattress_size"][2]
    on = scene["mattress_on"]
    th = jnp.where(on, th, 0.0)
    fx, ft = scene["frame_size"][0], scene["frame_size"][1]
    fz = hz + FRAME_END
    # no mattress: an empty box (lo > hi never hits); the frame's top is then the surface y = 0
    m_lo = jnp.where(on, jnp.stack([-hx, -th, -hz]), jnp.full(3, 1.0))
    m_hi = jnp.where(on, jnp.stack([hx, 0.0 * hx, hz]), jnp.full(3, -1.0))
    return dict(mattress=(m_lo, m_hi), frame=(jnp.stack([-fx, -th - ft, -fz]), jnp.stack([fx, -th, fz])),
                floor_y=scene["floor_y"], room_half=scene["room_half"])


def _room(origin, dirs, bed: dict):
    """Ray casting of the floor, walls, mattress and bed frame (`bed_of`). origin [3] and dirs
    [H, W, 3] in the table frame (dirs scaled so that t = camera depth).
    Returns (t [H, W], normal [H, W, 3], material [H, W]).

    Every surface's hit distance goes into one `[7, H, W]` stack and the nearest is an argmin
    (the first of equal ones, as the strict `<` of a running minimum keeps). A chain of running
    minima, each feeding four selects, had XLA duplicate the earlier links into every later
    one: 180 ms a frame at 576 x 1024 instead of a few."""
    big = jnp.float32(1e9)
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    inv = [1.0 / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9) for d in (dx, dy, dz)]
    ts, axes, signs, mats = [], [], [], []
    wx, wz = bed["room_half"][0], bed["room_half"][1]
    planes = ((1, bed["floor_y"], 1.0, _M["floor"]), (0, wx, -1.0, _M["wall"]), (0, -wx, 1.0, _M["wall"]),
              (2, wz, -1.0, _M["wall"]), (2, -wz, 1.0, _M["wall"]))
    for axis, val, sign, m in planes:
        t = (val - origin[axis]) * inv[axis]
        hit = (t > 0) & (dirs[..., axis] * sign < 0)
        ts.append(jnp.where(hit, t, big))
        axes.append(jnp.full(dx.shape, axis, jnp.int32))
        signs.append(jnp.full(dx.shape, sign, dirs.dtype))
        mats.append(jnp.full(dx.shape, m, jnp.int32))
    for (lo_b, hi_b), m in ((bed["mattress"], _M["mattress"]), (bed["frame"], _M["frame"])):
        tn = jnp.full(dx.shape, -big)
        tf = jnp.full(dx.shape, big)
        ax = jnp.zeros(dx.shape, jnp.int32)
        for a in range(3):
            t0 = (lo_b[a] - origin[a]) * inv[a]
            t1 = (hi_b[a] - origin[a]) * inv[a]
            lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
            ax = jnp.where(lo > tn, a, ax)
            tn, tf = jnp.maximum(tn, lo), jnp.minimum(tf, hi)
        d_ax = jnp.where(ax == 0, dx, jnp.where(ax == 1, dy, dz))
        hit = (tn <= tf) & (tn > 0) & jnp.all(lo_b <= hi_b)
        ts.append(jnp.where(hit, tn, big))
        axes.append(ax)
        signs.append(-jnp.sign(d_ax))
        mats.append(jnp.full(dx.shape, m, jnp.int32))
    t_all = jnp.stack(ts)  # [7, H, W]
    k = jnp.argmin(t_all, axis=0)
    pick = lambda xs: jnp.take_along_axis(jnp.stack(xs), k[None], axis=0)[0]  # noqa: E731
    best, axis_n, sign_n, mat = jnp.min(t_all, axis=0), pick(axes), pick(signs), pick(mats)
    # nothing hit (every candidate at `big`): argmin's first, the floor's entry, as the chain
    # started from best = big, axis 0, sign +1, material 0
    none = best >= big
    axis_n = jnp.where(none, 0, axis_n)
    sign_n = jnp.where(none, 1.0, sign_n)
    mat = jnp.where(none, 0, mat)
    # per pixel, computed once: a [H, W, 3] consumer otherwise recomputes the casting per channel
    best, axis_n, sign_n, mat = (materialise(x) for x in (best, axis_n, sign_n, mat))
    normal = jnp.stack([jnp.where(axis_n == a, sign_n, 0.0) for a in range(3)], -1)
    return best, normal, mat


# ---------------------------------------------------------------- rendering

def _vertex_normals(v, faces):
    fn = jnp.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = jnp.zeros_like(v).at[faces.reshape(-1)].add(jnp.repeat(fn, 3, axis=0))
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _view(geo, normals_v, R, t, K, size, raster, bed):
    """Depth [H, W], normal (table frame) [H, W, 3], material [H, W], points [H, W, 3],
    `cos_view` [H, W] (|cos| of the angle between the ray and the surface normal), body mask,
    overflow."""
    W, H = size
    vc = geo["vertices"] @ R.T + t
    r = render.rasterize(vc, geo["faces"], K, (H, W), face_mask=geo["draw"], tile=raster[0], max_tiles=raster[1])
    rays_c = render.pixel_rays(K, (H, W))
    origin = -R.T @ t
    dirs = rays_c @ R  # table frame (R^T applied to each row)
    t_room, n_room, m_room = _room(origin, dirs, bed)
    tri = r["mask"] & (r["depth"] < t_room)
    depth = jnp.where(tri, r["depth"], t_room)
    n_tri = render.interpolate(normals_v, geo["faces"], r["face"], r["bary"])
    normal = jnp.where(tri[..., None], n_tri, n_room)
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    mat = jnp.where(tri, geo["material"][jnp.maximum(r["face"], 0)], m_room)
    pts = origin + dirs * depth[..., None]
    ray = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    cos_view = jnp.abs(jnp.sum(ray * normal, -1))
    body = tri & (r["face"] < geo["num_body_faces"])
    return dict(depth=depth, normal=normal, material=mat, points=pts, cos_view=cos_view, body=body, face=r["face"],
                overflow=r["overflow"], blocks=r["blocks"])


def _stripes(p, period, angle):
    """Soft stripes in [0, 1] across the table plane (a clipped triangle wave)."""
    u = (p[..., 0] * jnp.cos(angle) + p[..., 2] * jnp.sin(angle)) / period
    tri = jnp.abs(u - jnp.floor(u) - 0.5) * 4 - 1  # in [-1, 1]
    return jnp.clip(0.5 + 2.0 * tri, 0.0, 1.0)


def _pattern(p, kind, period, angle):
    """0 plain, 1 stripes, 2 checks: a pattern weight in [0, 1] at table-frame points `p`."""
    st1 = _stripes(p, period, angle)
    st2 = _stripes(p, period, angle + np.pi / 2)
    return jnp.where(kind == 0, 0.0, jnp.where(kind == 1, st1, st1 * st2 + (1 - st1) * (1 - st2)))




def _albedo(v, scene, cover):
    """Linear RGB albedo [H, W, 3] from per-pixel material and table-frame position."""
    p, mat = v["points"], v["material"]
    c = jnp.clip(cover - 1, 0, 1)
    pattern = materialise(_pattern(p, scene["pattern"][c], scene["pattern_period"][c], scene["pattern_angle"][c]))
    ca = jnp.where(c == 0, scene["sheet_a"], scene["blanket_a"])
    cb = jnp.where(c == 0, scene["sheet_b"], scene["blanket_b"])
    palette = jnp.stack([jnp.zeros(3), scene["floor"], scene["wall"], scene["frame"], scene["mattress"],
                         scene["pillow"], ca, scene["skin"], scene["gown"], scene["pants"], scene["hair"],
                         jnp.array([0.45, 0.65, 0.85])])
    out = palette[mat]
    is_cover = (mat == _M["cover"])[..., None]
    out = jnp.where(is_cover, ca + pattern[..., None] * (cb - ca), out)
    # the clothing's pattern: the gown's and the pants' colour darkened along it
    cloth = materialise(_pattern(p, scene["cloth_pattern"], scene["cloth_period"], scene["cloth_angle"]))
    is_cloth = ((mat == _M["gown"]) | (mat == _M["pants"]))[..., None]
    out = jnp.where(is_cloth, out * (1.0 - 0.45 * cloth[..., None]), out)
    is_body = jnp.isin(mat, jnp.asarray(_BODY_MATERIALS))[..., None]
    out = jnp.where(is_body & scene["plain_body"], scene["plain_colour"], out)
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
    xp = jnp if isinstance(model.lbs_weights, jax.core.Tracer) else np
    dom = _face_joints(model)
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
        rows.append(xp.isin(dom, np.array(sorted(a for a in allowed if a >= 0))))
    return jnp.asarray(xp.stack(rows))


def _sensor(key, depth, cos_view, scene, cfg: SceneConfig):
    """Depth sensor model: noise ~ z^2, quantisation (a step growing with z^2, at least 1 mm),
    at discontinuities missing or flying pixels (between the near and the far surface), missing
    pixels at grazing angles and random dropouts. depth [H, W] metres -> uint16 mm."""
    k1, k2, k3, k4, k5, k6 = jax.random.split(key, 6)
    depth = materialise(depth)  # read by the four shifted neighbours below: computed once
    z = depth + jax.random.normal(k1, depth.shape) * scene["depth_noise"] * depth ** 2
    p = jnp.pad(depth, 1, mode="edge")
    H, W = depth.shape
    nb = jnp.stack([p[1 + a:1 + a + H, 1 + b:1 + b + W] for a, b in ((-1, 0), (1, 0), (0, -1), (0, 1))])
    diff = nb - depth
    far = jnp.argmax(jnp.abs(diff), 0)
    jump_to = jnp.take_along_axis(diff, far[None], 0)[0]  # the largest jump to a neighbour (signed)
    edge = jnp.abs(jump_to) > cfg.edge_jump
    u = jax.random.uniform(k2, depth.shape)
    drop = edge & (u < scene["edge_drop"])
    fly = edge & ~drop & (u < scene["edge_drop"] + scene["flying"] * (1 - scene["edge_drop"]))
    z = jnp.where(fly, z + jax.random.uniform(k3, depth.shape, minval=0.2, maxval=0.8) * jump_to, z)
    drop |= (cos_view < cfg.grazing_cos) & (jax.random.uniform(k4, depth.shape) < scene["grazing_drop"])
    drop |= jax.random.uniform(k5, depth.shape) < scene["dropout"]
    # quantised in inverse depth (as a disparity): a step of depth_quant * z^2 in depth
    q = jnp.maximum(scene["depth_quant"], 1e-9)
    zq = 1.0 / jnp.maximum(jnp.round(1.0 / jnp.maximum(z, 1e-3) / q) * q, 1e-6)
    z = jnp.where(scene["depth_quant"] > 0, zq, z)
    del k6
    mm = jnp.clip(jnp.round(z * 1000.0), 0, 65535)
    return jnp.where(drop | (depth <= 0), 0, mm).astype(jnp.uint16)


def _blur(img, sigma, radius=4):
    """Separable Gaussian blur of `img [H, W, C]` (sigma px; ~0: unchanged)."""
    d = jnp.arange(-radius, radius + 1, dtype=img.dtype)
    k = jnp.exp(-0.5 * (d / jnp.maximum(sigma, 1e-3)) ** 2)
    k = k / k.sum()
    img = materialise(img)  # the shading above is computed once, not once for each tap
    for axis in (0, 1):
        pad = [(radius, radius) if a == axis else (0, 0) for a in range(3)]
        p = jnp.pad(img, pad, mode="edge")
        n = img.shape[axis]
        img = sum(k[i] * jax.lax.slice_in_dim(p, i, i + n, axis=axis) for i in range(2 * radius + 1))
    return img


def _lighting(normal: jax.Array, light: jax.Array, on: jax.Array, colour: jax.Array) -> jax.Array:
    """The mean over the lights that are on of `colour * max(n . l, 0)` (clipped at 1): `normal
    [H, W, 3]`, unit `light [L, 3]`, `on [L]` (1 or 0), `colour [L, 3]` -> `[H, W, 3]`.

    Written out light by light: as einsums over the pixels these were dots batched under vmap,
    which XLA's CPU backend ran at a fraction of the multiply-adds' speed (a frame took 25%
    longer)."""
    lit = 0.0
    for i in range(light.shape[0]):
        lam = jnp.clip(normal[..., 0] * light[i, 0] + normal[..., 1] * light[i, 1] + normal[..., 2] * light[i, 2],
                       0.0, 1.0)
        lit = lit + (lam * on[i])[..., None] * colour[i]
    return lit / jnp.maximum(jnp.sum(on), 1.0)


def _shade(key, v, scene, cover, cfg):
    alb = _albedo(v, scene, cover)
    light = scene["lights"] / jnp.linalg.norm(scene["lights"], axis=-1, keepdims=True)  # [L, 3]
    on = scene["light_on"].astype(jnp.float32)
    lit = _lighting(v["normal"], light, on, scene["light_colour"])
    amb = scene["ambient"]
    img = alb * (amb + (1.0 - amb) * lit) * scene["white_balance"]
    img = _blur(img, scene["blur"])
    # sensor noise on the luminance, uniform with the given sigma
    lum = jax.random.uniform(key, img.shape[:2], minval=-1.0, maxval=1.0)[..., None]
    img = img * (1 + np.sqrt(3) * scene["color_noise"] * lum)
    srgb = jnp.clip(img, 0.0, 1.0) ** (1.0 / scene["gamma"])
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
    must be 0), `depth_K`, `rgb_K` [3, 3] and `jpeg_quality` (0: none; what the writer
    applies, `data_synth.slp`: JPEG is not in this jittable function).
    """
    kd, kr, kn = jax.random.split(key, 3)
    geo = scene_geometry(model, scene, cover, cfg)
    nv = _vertex_normals(geo["vertices"], jnp.asarray(geo["faces"]))
    Kd, Kr = scene["depth_K"], scene["rgb_K"]
    bed = bed_of(scene)
    dv = _view(geo, nv, scene["depth_R"], scene["depth_t"], Kd, cfg.depth_size, cfg.depth_raster, bed)
    rv = _view(geo, nv, scene["rgb_R"], scene["rgb_t"], Kr, cfg.rgb_size, cfg.rgb_raster, bed)
    kp = geo["keypoints"]

    def proj(K, R, t):
        c = kp @ R.T + t
        return (c[:, :2] / c[:, 2:]) * jnp.stack([K[0, 0], K[1, 1]]) + jnp.stack([K[0, 2], K[1, 2]])

    allowed = _allowed_faces(model)
    occ = _keypoint_occlusion(geo, scene["depth_R"], scene["depth_t"], geo["num_body_faces"], allowed)
    return dict(
        rgb=_shade(kr, rv, scene, cover, cfg), depth_mm=_sensor(kd, dv["depth"], dv["cos_view"], scene, cfg), depth=dv["depth"],
        normal=dv["normal"], material=dv["material"], body=dv["body"], keypoints3d=kp,
        joints3d=geo["joints"], kp_depth=proj(Kd, scene["depth_R"], scene["depth_t"]),
        kp_rgb=proj(Kr, scene["rgb_R"], scene["rgb_t"]), occluded=occ,
        overflow=dv["overflow"] + rv["overflow"], blocks=jnp.stack([dv["blocks"], rv["blocks"]]),
        cover=jnp.asarray(cover, jnp.int32), depth_K=Kd, rgb_K=Kr, jpeg_quality=scene["jpeg_quality"])


def empty_table(scene: dict) -> dict:
    """The same scene with nobody on the table: the body is moved 10 m under the floor (the
    floor hides it; the pillow keeps its own shape), for a table calibration frame with the
    scene's cameras. Render it uncovered."""
    out = dict(scene)
    out["transl"] = jnp.asarray(scene["transl"]).at[..., 1].add(-10.0)
    return out


def _render_batch_impl(keys, model, scenes, covers, cfg):
    return jax.vmap(render_scene, in_axes=(0, None, 0, 0, None))(keys, model, scenes, covers, cfg)


# XLA's CPU options for the batched render: no YNNPACK fusions (XLA's own loops instead), 25% faster
# a frame (bench_render.py's docstring). The values then differ from a default `jax.jit`'s by float
# rounding (which edge a few silhouette pixels fall on).
_RENDER_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@cache
def _render_batch_for(backend: str):
    return jax.jit(_render_batch_impl, static_argnums=(4,),
                   compiler_options=dict(_RENDER_CPU_OPTIONS) if backend == "cpu" else None)


def _render_batch(keys, model, scenes, covers, cfg):
    return _render_batch_for(jax.default_backend())(keys, model, scenes, covers, cfg)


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
