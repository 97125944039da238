"""`refine`: a depth-aware fit of SMPL to one RGB-D frame, starting from `predict`'s output.

Letters: B batch, H x W the depth frame, K = 14 keypoints, J = 24 SMPL joints, V mesh
vertices, V' the fit's vertex subset (every `vertex_stride`-th vertex), P = `points` depth samples,
G x G the sample grid over `predict`'s box (`grid`).

    pred = patient_jax.predict(params, rgbd)
    refined, aux = patient_jax.refine(params.body, pred, rgbd)   # aux["before"], aux["after"]

What is fitted: the translation, the root orientation (a rotation after `predict`'s), the 23
body joints as intrinsic XYZ Euler angles in each joint's frame (`data_synth.poses`'
convention, so that the lying-pose joint limits are boxes: after every step the angles are
projected into them), and the betas. `steps` Adam steps, learning rates per group, a cosine
decay; one jitted, vmapped function (one compile per batch shape and config).

**What each depth sample sees** (`infer.surfaces`): a `grid x grid` sample grid over
`predict`'s box is classified by the surface head (`surfaces="head"`: `models.SurfaceNet`, the
shipped `surface-small`, from the RGB, the height above the table, the depth's validity and
`predict`'s mesh silhouette) into the body seen directly, a cover, or other (mattress,
pillow, bed, room). `surfaces="height"` is the rule it replaced: every sample more than
`fg_height` above the table is the body. Each sample is used for what it is:
- **body** samples attract the surface (the `depth` term);
- **cover** samples bound it from above (the `cover` term): the body lies at or below the
  cover, minus its thickness, and is not fitted to it;
- **other** samples are dropped (the free-space term still keeps the mesh behind them).

The objective, every term a mean weighted in `RefineConfig`:
- **depth**: `points` body samples (more than `fg_height` above the table, below 1 m),
  back-projected, each against the tangent plane of its nearest camera-facing mesh vertex,
  and each camera-facing vertex that projects onto a body sample against its nearest point;
  Geman-McClure `r^2 / (r^2 + sigma^2)`. Sigma is annealed linearly from `depth_sigma_start`
  at step 0 to `depth_sigma` at step `(steps - 1) / 2`, then held (`aux["sigma"]`).
- **cover**: `cover_bound`: a vertex projecting onto a cover sample may stand no higher above
  the table than the cover there minus its thickness, `max(0, h - (h_cover - t))`, `h_cover`
  the highest cover sample within `cover_window` grid cells (a mesh a few centimetres off
  sideways is not pushed down where the cover falls away beside the body),
  Charbonnier-penalised (`cover_sigma`), the mean over those vertices. `t` is the frame's own
  estimate (`estimate_thickness`): the `thickness_quantile` of the heights of the cover
  samples outside the mesh's silhouette and under 8 cm (where the cover lies on the mattress),
  at least `cover_thickness`; else `cover_thickness`.
- **cover_rest**: a weak pull the other way: each camera-facing vertex under a cover sample
  that lies more than the thickness below it, Geman-McClure (`depth_sigma`) in the gap, so
  that where the cover rests on the body it tells the body's top, and where it tents between
  limbs or drapes to the mattress it lets go.
- **free space**: no mesh vertex may be nearer to the camera than the depth measured at its
  pixel: `max(0, d - z - free_margin)`, Charbonnier-penalised (`free_sigma`).
- **free_head**: the same over the head's vertices alone (skinned at least half to
  `HEAD_JOINTS`), their own mean: in `free_space`'s mean over every vertex a head standing
  10 cm in front of the depth (a prone patient's head pitched up off the pillow) is diluted
  twenty-fold. Against the nearest valid depth within `free_head_window` px (`free_space`'s
  within `free_window`): the rim of a bare head a little wider or off to the side projects onto
  the pillow below it, and pushing it behind the pillow sinks the whole head. With
  `free_head_reach` > 0 a head vertex's excess `e` counts as `reach * tanh(e / reach)`: one that
  stands far in front of what it sees (a head a few centimetres off sideways sees the pillow's
  far side or the floor beyond the bed) stops pushing, where a prone head pitched up a few
  centimetres keeps its push.
- **outline**: every fit vertex projects inside what the frame shows of the patient: the
  sample grid's body and cover cells (and those without depth), `distance_to_mask`. A vertex's
  distance from there in px (`outline_distance`, bilinear, so that its gradient moves the
  projection sideways), less one cell of slack, Charbonnier-penalised (`outline_sigma`), the
  mean over the fit's vertices (**outline_head**: the same over the head's vertices alone,
  `HEAD_JOINTS`, their own mean). The depth tests (`free_space`, `free_head`) can only push a
  vertex back along its ray; a head off sideways over the pillow is moved back in by this.
- **keypoints**: the model's 14 keypoints projected, against `predict`'s fused 2D
  keypoints, weighted by their confidence; Geman-McClure in px (`keypoint_sigma`): the
  confidence-weighted mean, so a zero-confidence keypoint counts for nothing.
- **pose**: the Euler angles' squared distance to the start's, in `pose_sigma` units (and
  the joint limits, by projection). Each joint's share is multiplied by
  `1 + pose_cover * c_j`, `c_j` the covered fraction of its part: of `predict`'s vertices
  skinned to joint j (`lbs_weights`) that project onto a body or cover sample, the weighted
  share on cover samples (`aux["covered"] [J]`). Under a cover the depth only bounds the body,
  so a covered limb keeps `predict`'s articulation (from the 2D keypoints and the regressor's
  prior): at the default 1000 a covered part is all but held there, a bare one fitted freely.
- **betas**: the standard normal prior, the mean of `betas^2`, plus `betas_cover` times the
  covered share of the body (of `predict`'s vertices on body or cover samples, the share on cover
  samples) times the mean squared distance to `predict`'s betas: under a cover the shape comes
  from the regressor's prior, not from the cover's outline.
- **table**: no vertex more than `table_margin` below the table plane (squared, in cm). What its
  gradient moves is `table_gradient`: "all" the parameters; "limbs" the limbs', neck's and head's
  rotations only (the root's orientation, the spine, `TABLE_LOCKED`, the translation and the
  betas held for it, by a second forward pass with those stopped), so that a limb through the
  table is bent back up, not used to tilt the trunk and head away from their depth;
  "limbs_transl" those and the translation (a limb held by a cover's pose prior lifts the whole
  body instead). In the rigid stage, which moves only the root and the translation, "limbs"
  weighs the starts without moving them and "limbs_transl" moves the translation.
- **contact**: the patient rests on the table: the mean height of the `contact_vertices`
  lowest vertices of the current pose (whichever part lies lowest: the back of a supine
  patient, the front of a prone one, the side of a lateral one, or a limb) may float no more
  than `contact_margin` above the plane (Charbonnier, in cm: a bounded pull, as the lowest
  part changes with the pose during the fit). Its gradient moves the translation
  only: resting on the table lifts or lowers the body and never bends it (the single lowest
  vertex, tried before, dragged the pose). Our scenes rest the body on its lowest vertex
  (0-5 mm sunk), which is often not the trunk (`data_synth.scene`), so the trunk is not assumed.
- **sink**: the patient lies on the table, not in it: the mean height of the `contact_vertices`
  lowest trunk vertices (skinned at least half to the pelvis and spine; the gradient through the
  translation only, as `contact`'s) may sink no more than `table_margin` below the plane
  (Charbonnier, in cm). A limb through the table is `table`'s to bend back: lifting the whole
  body by it (the lowest vertices of any part, tried first) wrecked the uncovered fits. Under a
  cover nothing else holds the body up: the cover only bounds it from above, and `table`'s mean
  over every vertex is diluted by the many that are well above the plane. `lift_start` (0 off, 1
  all of it) moves each start up along the normal by that depth before the fit; `aux["before"]`
  is still predict's start as it came, `aux["curve"][0]` the lifted start's objective.
- **facing**: which way the head faces, `(cos - f)^2`: `cos` the fitted head's forward axis (the
  face's) against the table's normal, `f` the facing head's estimate from an RGB-D crop around
  `predict`'s head keypoints (`infer.facing`, the shipped `facing-small`; 1 face up, -1 face down),
  or the caller's own (`refine(..., facing=...)`: the scanner's patient position, say). The
  estimate is computed before the fit and enters it as data, so the fit compiles the same with
  or without it. Without gradients: it weighs the starts (a supine body against the same body turned over and
  mirrored, which the 2D keypoints cannot tell apart), it never turns the head. Under a cover the
  head is what stays bare; the face against the hair tells the two apart where the depth does not.

**Hypotheses** (gross failures): before the fit, `orientations` rotations of `predict`'s body
about its long axis (2: 0 and 180 degrees, supine against prone; 4 adds the quarter turns, the
lateral orientations, which validation on the resting scenes rejected: under a cover a quarter-turned
body fitted the cover's bound as well and won on frames `predict` had right), each also
mirrored left-right if `flips`, are each aligned rigidly (root rotation and translation,
`rigid_steps` Adam steps at `depth_sigma_start`, the pose held). `predict`'s start and the best
of the others by that rigid objective are both fitted in full (one batched fit), and the lower
final objective less the pose prior is kept (`select_on_pose` off, the default: each start's
prior is centred on its own start, so it says how far each fit moved, not which start is right;
on validation B the full objective's choice made the blanket's root-aligned MPJPE worse than
`predict`'s); the other start must be lower by more than `start_margin` of predict's (0: any
amount), and a start turned about the long axis by `turn_margin` more (on validation B at
`turn_margin` 0, the turned starts were kept on 9 of 180 frames and ended over 200 mm off on 4 of
them; the mirrored ones on 4 of 45). `aux["hypothesis"]` is the start kept, `aux["hypothesis_loss"]` the rigid
objectives, `aux["fit_loss"]` the two final ones, `aux["fit_terms"]` their terms and
`aux["fit_keypoints3d"]` their keypoints: what the start not kept would have given. Choosing on the rigid objective alone picked wrong
starts on the validation split (RESULTS.md).

**Fit quality** (`aux["quality"]`, in [0, 1]): the mean of the fraction of body samples within
`quality_depth` of the fitted surface and the confidence-weighted fraction of keypoints within
`quality_px` of the detector's (the keypoints alone when no body sample is seen); the parts
are `aux["quality_depth"]`, `aux["quality_keypoints"]`.

The table plane is `predict`'s own mattress fit of the depth frame (`geometry.mattress_plane`)
unless a calibrated `geometry.TablePlane` is given (`table=`); under a blanket that covers
the mattress the frame's own fit is the blanket's top.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

import smpl
from data_synth.poses import joint_limits
from patient_jax.geometry.table import TablePlane, mattress_plane, plane_in_camera
from patient_jax.infer.facing import HEAD_JOINT, FacingHead, facing_of, head_crop, load_facing_head
from patient_jax.infer.surfaces import SurfaceHead, grid_cells, load_surface_head, surface_inputs, surface_probs
from patient_jax.infer.types import PredictConfig, PredictParams, Prediction, check_input
from patient_jax.xla import jit
from smpl.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["RefineConfig", "refine", "refine_loss", "start_kept", "euler_from_matrix", "free_space", "nearest_depth",
           "TERMS", "cover_bound", "mirror_pose", "SURFACE_MODES", "TRUNK_JOINTS", "trunk_mask", "TABLE_GRADIENTS",
           "TABLE_LOCKED", "HEAD_JOINTS", "head_mask", "VALUE_FIELDS", "distance_to_mask", "outline_distance"]

TERMS = ("depth", "cover", "cover_rest", "free_space", "free_head", "outline", "outline_head", "keypoints", "pose",
         "limits", "betas", "table", "contact", "sink", "facing")
SURFACE_MODES = ("head", "height")
TABLE_GRADIENTS = ("all", "limbs", "limbs_transl")  # what the table term moves (`RefineConfig.table_gradient`)


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """`refine`'s weights and settings (the module docstring). The values marked "validation"
    were chosen on the validation split (`experiments/tune_refine.py`, RESULTS.md). The
    real-valued fields (`VALUE_FIELDS`: weights, learning rates, kernels, margins) are arguments
    of the compiled fit, so configs that differ in them alone share one compile; the counts,
    switches and modes are static."""

    steps: int = 60  # validation (issue 23): 60 against 100
    lr_transl: float = 0.01  # metres per Adam step (before the cosine decay)
    lr_root: float = 0.01  # radians
    lr_pose: float = 0.02  # radians
    lr_betas: float = 0.05
    w_depth: float = 1.0
    w_cover: float = 1.0
    w_cover_rest: float = 0.0
    w_free_space: float = 0.005  # validation (issue 21): 0.02 -> 0.005
    w_free_head: float = 0.02  # validation (issue 23): 0, 0.005, 0.01, 0.02, 0.05 (pooled over B and C)
    w_outline: float = 0.0  # validation (issue 23): 0, 0.1, 0.3, 1 (B better, C worse: a split)
    w_outline_head: float = 3.0  # validation (issue 23): 0, 0.1, 0.3, 1, 3 (pooled over B and C; 1 and 3 a tie, 3 the lower max)
    w_keypoints: float = 0.05  # validation (issue 21): 0.2 -> 0.05
    w_pose: float = 0.05
    w_limits: float = 1.0  # squared radians outside the joint limits, in units of 0.1 rad
    w_betas: float = 0.01
    betas_cover: float = 100.0  # validation (issue 23): 0, 10, 100, 1000; the pull to predict's betas, x covered share
    w_table: float = 0.05
    table_gradient: str = "all"  # validation (issue 23): "all", "limbs", "limbs_transl" (a tie); what the table term moves
    w_contact: float = 0.0  # validation (issue 23): 0 against 0.02
    w_sink: float = 0.03  # validation (issue 23): 0, 0.03, 0.1, 0.3, 1
    w_facing: float = 0.0  # validation (issue 23): 0, 0.1, 0.3, 1; the facing head against each start's head
    depth_sigma: float = 0.02  # metres (the end of the fit)
    depth_sigma_start: float = 0.1  # annealed from this to depth_sigma over the first half of the steps
    free_sigma: float = 0.01  # metres
    free_margin: float = 0.005  # metres a vertex may stand in front of the measured depth
    outline_sigma: float = 4.0  # px: the outline term's Charbonnier scale
    keypoint_sigma: float = 8.0  # px
    pose_sigma: float = 0.5  # radians
    pose_cover: float = 1000.0  # validation (issue 23, resting scenes): 20, 100, 300, 1000; the prior on a covered part is (1 + pose_cover) x
    table_margin: float = 0.01  # metres a vertex may sink below the table plane
    lift_start: float = 0.0  # validation (issue 23): 0, 1; each start lifted by this x its trunk's sink before the fit
    contact_margin: float = 0.01  # metres the lowest vertices' mean height may float above the table
    contact_vertices: int = 4  # how many of the lowest vertices rest on the table
    cover_sigma: float = 0.01  # metres
    cover_window: int = 2  # validation (issue 23): 1, 2, 4; grid cells: the bound takes the highest cover sample this near
    cover_thickness: float = 0.003  # metres: the thinnest cover (a sheet); the bound's thickness at least
    estimate_thickness: bool = False  # validation (issue 23): off
    thickness_quantile: float = 0.2
    fg_height: float = 0.02  # metres above the table that count as the patient's surface
    surfaces: str = "head"  # "head" (the learned surface head) or "height" (every sample above fg_height is body)
    points: int = 256  # P body samples, drawn from the grid over the box
    grid: int = 64  # the grid's side (grid^2 candidate pixels; the head's grid)
    vertex_stride: int = 4  # the fit uses every n-th vertex
    free_window: int = 2  # px: the free-space test uses the nearest depth within this radius (silhouette edges)
    free_head_window: int = 2  # validation (issue 23): 2, 4, 8, 12; px: the same radius for free_head (a head's rim beside the pillow)
    free_head_facing: float = -1.0  # validation (issue 23): -1, 0, 0.3, 0.6; free_head counts the head vertices whose normal's cosine to the camera is at least this (-1: all)
    free_head_reach: float = 0.0  # validation (issue 23): 0, 0.02, 0.05, 0.1; metres; > 0: free_head's excess e counts as reach * tanh(e / reach), saturated (0: as free_space)
    fit_betas: bool = True
    orientations: int = 2  # validation (issue 23, resting scenes): 1, 2, 4; rotations about the long axis by k * 360 / orientations degrees
    flips: bool = True  # and each mirrored left-right
    rigid_steps: int = 10
    select_on_pose: bool = False  # validation (issue 23): True, False; the fitted starts compared with their pose priors
    start_margin: float = 0.0  # validation (issue 23): 0, 0.05, 0.1, 0.2, 0.4; the other start wins only below (1 - this) x predict's
    turn_margin: float = 0.0  # validation (issue 23): 0, 0.1, 0.2, 0.3, 0.5; a start turned about the long axis needs this much more
    quality_depth: float = 0.03  # metres
    quality_px: float = 16.0

    def __post_init__(self):
        if self.steps < 0 or self.rigid_steps < 0:
            raise ValueError(f"RefineConfig: steps and rigid_steps must be >= 0, got {self.steps}, {self.rigid_steps}")
        if not (1 <= self.points <= self.grid**2) or self.grid < 4 or self.grid % 4 or self.vertex_stride < 1:
            raise ValueError(f"RefineConfig: need grid >= 4 (a multiple of 4), 1 <= points <= grid^2 and "
                             f"vertex_stride >= 1, got grid {self.grid}, points {self.points}, vertex_stride "
                             f"{self.vertex_stride}")
        if self.surfaces not in SURFACE_MODES:
            raise ValueError(f"RefineConfig: surfaces must be one of {SURFACE_MODES}, got {self.surfaces!r}")
        if self.table_gradient not in TABLE_GRADIENTS:
            raise ValueError(f"RefineConfig: table_gradient must be one of {TABLE_GRADIENTS}, got "
                             f"{self.table_gradient!r}")
        if self.orientations not in (1, 2, 4):
            raise ValueError(f"RefineConfig: orientations must be 1, 2 or 4, got {self.orientations}")
        for name in ("cover_window", "free_window", "free_head_window"):
            if getattr(self, name) < 0:
                raise ValueError(f"RefineConfig: {name} must be >= 0, got {getattr(self, name)}")
        if self.contact_vertices < 1:
            raise ValueError(f"RefineConfig: contact_vertices must be >= 1, got {self.contact_vertices}")
        if not (0 <= self.start_margin < 1 and 0 <= self.turn_margin < 1):  # a sum of 1 or more: never turned
            raise ValueError(f"RefineConfig: start_margin and turn_margin must be in [0, 1), got {self.start_margin}, "
                             f"{self.turn_margin}")
        if not 0 <= self.lift_start <= 1:
            raise ValueError(f"RefineConfig: lift_start must be in [0, 1], got {self.lift_start}")
        if not 0 < self.thickness_quantile < 1:
            raise ValueError(f"RefineConfig: thickness_quantile must be in (0, 1), got {self.thickness_quantile}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.startswith(("w_", "lr_")) and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig: {f.name} must be finite and >= 0, got {v}")
        for name in ("depth_sigma", "depth_sigma_start", "free_sigma", "keypoint_sigma", "pose_sigma", "cover_sigma",
                     "outline_sigma", "quality_depth", "quality_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RefineConfig: {name} must be > 0, got {getattr(self, name)}")
        if not (np.isfinite(self.betas_cover) and self.betas_cover >= 0):
            raise ValueError(f"RefineConfig: betas_cover must be finite and >= 0, got {self.betas_cover}")
        if not (np.isfinite(self.free_head_reach) and self.free_head_reach >= 0):
            raise ValueError(f"RefineConfig: free_head_reach must be finite and >= 0 (metres; 0: off), got "
                             f"{self.free_head_reach}")
        if not -1.0 <= self.free_head_facing <= 1.0:
            raise ValueError(f"RefineConfig: free_head_facing is a cosine, in [-1, 1], got {self.free_head_facing}")
        if not self.cover_thickness >= 0:
            raise ValueError(f"RefineConfig: cover_thickness must be >= 0, got {self.cover_thickness}")

    @property
    def hypotheses(self) -> int:
        return self.orientations * (2 if self.flips else 1)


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


def _pixels(v, K):
    """Camera-frame points `[N, 3]` -> their pixel coordinates `u, w [N]` (depth clamped at 1 mm)."""
    zs = jnp.maximum(v[:, 2], 1e-3)
    return K[0, 0] * v[:, 0] / zs + K[0, 2], K[1, 1] * v[:, 1] / zs + K[1, 2]


def free_space(vertices: ArrayLike, depth: ArrayLike, K: ArrayLike, margin: float = 0.0) -> jax.Array:
    """`vertices [N, 3]` (camera frame), `depth [H, W]` metres (0 = missing), `K [3, 3]` ->
    `[N]` metres by which each vertex stands in front of the depth measured at its pixel
    (nearest pixel; 0 behind it, off the frame, or where depth is missing)."""
    v = jnp.asarray(vertices)
    d = jnp.asarray(depth)
    K = jnp.asarray(K)
    H, W = d.shape
    z = v[:, 2]
    u, w = _pixels(v, K)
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


def _argmin(d, axis):
    """`jnp.argmin` as a min and a masked sum of indices (XLA's CPU argmin, a variadic
    reduction, is 2-3x slower at [P, V']); ties take the smallest index."""
    m = jnp.min(d, axis, keepdims=True)
    n = d.shape[axis]
    iota = jax.lax.broadcasted_iota(jnp.int32, d.shape, axis % d.ndim)
    return jnp.min(jnp.where(d <= m, iota, n), axis).clip(0, n - 1)


def distance_to_mask(mask: ArrayLike) -> jax.Array:
    """`mask [R, C]` bool (R rows, C columns) -> `[R, C]` the Euclidean distance, in cells, from
    each cell to the nearest cell of the mask (0 on it; `R + C` everywhere when the mask is
    empty). Exact, in two separable passes (a column pass, then a row pass over its squared
    distances), `[R, R, C]` and `[R, C, C]` intermediates."""
    m = jnp.asarray(mask, bool)
    if m.ndim != 2:
        raise ValueError(f"distance_to_mask: mask must be [rows, cols], got shape {m.shape}")
    R, C = m.shape
    big = float((R + C) ** 2)
    i = jnp.arange(R, dtype=jnp.float32)
    j = jnp.arange(C, dtype=jnp.float32)
    col = jnp.min(jnp.where(m[None, :, :], (i[:, None, None] - i[None, :, None]) ** 2, big), 1)  # [G, W]
    d2 = jnp.min(col[:, None, :] + (j[:, None] - j[None, :])[None] ** 2, -1)  # [G, W]
    return jnp.sqrt(jnp.minimum(d2, big))


def outline_distance(vertices: ArrayLike, distance: ArrayLike, K: ArrayLike, box: ArrayLike) -> jax.Array:
    """`vertices [N, 3]` (camera frame), `distance [G, G]` (`distance_to_mask` of the sample
    grid over `box` (x0, y0, side px), cells) -> `[N]` px: each vertex's distance from its
    projection to the mask, bilinear between the cells' centres (differentiable in the
    projection; clamped at the grid's border)."""
    v = jnp.asarray(vertices)
    d = jnp.asarray(distance)
    if v.ndim != 2 or v.shape[-1] != 3 or d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] < 2:
        raise ValueError(f"outline_distance: need vertices [N, 3] and a square distance grid [G, G], G >= 2, got "
                         f"{v.shape} and {d.shape}")
    G = d.shape[0]
    u, w = _pixels(v, K)
    # the grid's cells: [box0 - 0.5 + c * side / G, ... + side / G) (`grid_cells`); centres at c + 0.5
    gu = jnp.clip((u - (box[0] - 0.5)) / box[2] * G - 0.5, 0.0, G - 1.0)
    gv = jnp.clip((w - (box[1] - 0.5)) / box[2] * G - 0.5, 0.0, G - 1.0)
    u0 = jnp.clip(jnp.floor(gu), 0, G - 2).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(gv), 0, G - 2).astype(jnp.int32)
    fu, fv = gu - u0, gv - v0
    val = ((1 - fv) * ((1 - fu) * d[v0, u0] + fu * d[v0, u0 + 1]) + fv * ((1 - fu) * d[v0 + 1, u0] + fu * d[v0 + 1, u0 + 1]))
    return val * box[2] / G


def cover_bound(height: ArrayLike, cover_height: ArrayLike, thickness: ArrayLike) -> jax.Array:
    """How far (metres, >= 0) a vertex at `height` above the table stands above what a cover
    at `cover_height` allows, the body lying at or below the cover less its `thickness`:
    `max(0, height - (cover_height - thickness))` (broadcast)."""
    return jnp.maximum(jnp.asarray(height) - (jnp.asarray(cover_height) - jnp.asarray(thickness)), 0.0)


_PAIRS = [(i, smpl.SMPL_JOINT_NAMES.index("R_" + n[2:])) for i, n in enumerate(smpl.SMPL_JOINT_NAMES)
          if n.startswith("L_")]
_MIRROR = np.arange(len(smpl.SMPL_JOINT_NAMES))
for _a, _b in _PAIRS:
    _MIRROR[_a], _MIRROR[_b] = _b, _a


TRUNK_JOINTS = ("Pelvis", "Spine1", "Spine2", "Spine3")  # the back and buttocks: the sink term's trunk
TABLE_LOCKED = TRUNK_JOINTS  # the joints whose rotations the table term does not move (`table_gradient`)


HEAD_JOINTS = ("Neck", "Head")  # the free_head term's vertices (the isocentre's head part)


def _skinned_to(body: smpl.BodyModel, joints: tuple[str, ...]) -> jax.Array:
    """`[V]` bool: the vertices skinned at least half to `joints`."""
    names = list(body.joint_names)
    return jnp.sum(jnp.asarray(body.lbs_weights)[:, jnp.asarray([names.index(n) for n in joints])], -1) >= 0.5


def head_mask(body: smpl.BodyModel) -> jax.Array:
    """`[V]` bool: the vertices skinned at least half to `HEAD_JOINTS` (the `free_head` term's)."""
    return _skinned_to(body, HEAD_JOINTS)


def trunk_mask(body: smpl.BodyModel) -> jax.Array:
    """`[V]` bool: the vertices skinned at least half to `TRUNK_JOINTS` (the `sink` term's trunk)."""
    return _skinned_to(body, TRUNK_JOINTS)


def mirror_pose(pose: ArrayLike) -> jax.Array:
    """`pose [24, 3]` axis-angle -> the body mirrored left-right about its own sagittal plane,
    in the same place: every left joint takes its right partner's rotation with the y and z
    components negated (and the reverse); the root's orientation is kept."""
    p = jnp.asarray(pose)
    m = p[_MIRROR] * jnp.array([1.0, -1.0, -1.0], p.dtype)
    return jnp.concatenate([p[:1], m[1:]], 0)


def _mesh_terms(verts, kp3, euler, start_euler, betas, data, body: smpl.BodyModel, cfg: RefineConfig, sigma,
                contact_verts, head_forward, normals=None, table_verts=None):
    """The objective's terms on a posed mesh `verts [V, 3]` (camera frame) and its keypoints
    `kp3 [K, 3]`; also the residuals `quality` and the contact vertices use. `contact_verts`:
    `verts` with gradients through the translation only; `head_forward [3]`: the head joint's
    forward axis (camera frame); `normals [V', 3]`: the fit vertices' normals when known (the
    rigid stage rotates them), else computed; `table_verts [V, 3]`: `verts` with the table term's
    gradients (`table_gradient`), default `verts`."""
    K = data["K"]
    sg = jax.lax.stop_gradient
    sub = verts[::cfg.vertex_stride]
    if normals is None:
        normals = _subset_normals(verts, np.asarray(body.faces), cfg.vertex_stride)
    normals = sg(normals)
    toward = -jnp.sum(normals * sub, -1) / jnp.maximum(jnp.linalg.norm(sub, axis=-1), 1e-9)  # cosine to the camera
    facing = toward > 0.0  # the normal points at the camera (at the origin)
    pts, valid = data["points"], data["valid"]
    # the correspondences (nearest neighbours) are found without gradients, then the residuals are
    # differentiated through small gathers: no [P, V'] array in the backward pass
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
    to_mesh = jnp.sum(_gm(r2, sigma) * vw) / jnp.maximum(jnp.sum(vw), 1.0)
    # and the mesh to the data: each camera-facing vertex that projects onto a body sample, to its nearest point
    cell, on_grid = grid_cells(sub, K, data["box"], cfg.grid)
    cls = jnp.where(on_grid, data["cell_class"][cell], 0)
    near_p = _argmin(jnp.where(valid[:, None], d2, jnp.inf), 0)  # [V']
    mw = sg((cls == 1) & facing & jnp.any(valid)).astype(jnp.float32)
    d2v = jnp.sum((sub - pts[near_p]) ** 2, -1)
    to_data = jnp.sum(_gm(d2v, sigma) * mw) / jnp.maximum(jnp.sum(mw), 1.0)
    depth = 0.5 * (to_mesh + to_data)
    h = sub @ data["normal"] + data["offset"]
    on_cover = (cls == 2).astype(jnp.float32)
    below_cover = data["cover_height"][cell] - data["thickness"]
    over = cover_bound(h, data["cover_height"][cell], data["thickness"])
    cover = jnp.sum((jnp.sqrt(1.0 + (over / cfg.cover_sigma) ** 2) - 1.0) * on_cover) / jnp.maximum(
        jnp.sum(on_cover), 1.0)
    # and a weak, robust pull up to it from the camera-facing vertices under it: a cover rests on the
    # body's top where it is over the body (where it tents between limbs, the kernel lets go)
    top = on_cover * sg(facing).astype(jnp.float32)
    gap = jnp.maximum(below_cover - h, 0.0)
    rest = jnp.sum(_gm(gap**2, cfg.depth_sigma) * top) / jnp.maximum(jnp.sum(top), 1.0)

    def free_charbonnier(excess):
        return jnp.sqrt(1.0 + (excess / cfg.free_sigma) ** 2) - 1.0

    ahead = free_space(sub, data["near_depth"], K, cfg.free_margin)
    free = jnp.mean(free_charbonnier(ahead))
    # the head's vertices, those turned toward the camera at least free_head_facing: a rim vertex's normal
    # grazes its ray, and pushing it back along the ray (off the pillow beside the head) sinks the head
    hw = (data["head"] & (toward >= cfg.free_head_facing)).astype(jnp.float32)
    ahead_h = ahead if "near_depth_head" not in data else free_space(sub, data["near_depth_head"], K, cfg.free_margin)
    # saturated at free_head_reach (> 0): a head vertex far in front of what it sees (the pillow's far side,
    # the floor beyond the bed: the head is off sideways) stops pushing the head back along the ray
    reach = jnp.maximum(cfg.free_head_reach, 1e-9)
    ahead_h = jnp.where(cfg.free_head_reach > 0, reach * jnp.tanh(ahead_h / reach), ahead_h)
    free_head = jnp.sum(free_charbonnier(ahead_h) * hw) / jnp.maximum(jnp.sum(hw), 1.0)
    # outline: every vertex projects inside what the frame shows of the patient (body, cover or no
    # depth), beyond one cell of slack; a head off sideways over the pillow is moved back in, not down
    off = jnp.maximum(outline_distance(sub, data["outline"], K, data["box"]) - data["box"][2] / cfg.grid, 0.0)
    off_c = jnp.sqrt(1.0 + (off / cfg.outline_sigma) ** 2) - 1.0
    outline = jnp.mean(off_c)
    head_w = data["head"].astype(jnp.float32)
    outline_head = jnp.sum(off_c * head_w) / jnp.maximum(jnp.sum(head_w), 1.0)
    zs = jnp.maximum(kp3[:, 2:], 1e-3)
    uv = kp3[:, :2] / zs * jnp.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
    e2 = jnp.sum((uv - data["keypoints"]) ** 2, -1)
    cw = data["confidence"]
    kps = jnp.sum(_gm(e2, cfg.keypoint_sigma) * cw) / jnp.maximum(jnp.sum(cw), 1e-6)
    pose = jnp.mean(((euler - start_euler) / cfg.pose_sigma) ** 2 * (1.0 + cfg.pose_cover * data["covered"][1:, None]))
    limits = jnp.mean(_violation(euler, _limits())) / 0.1**2
    # the betas: the standard normal prior, and under a cover a pull to predict's (the cover's outline
    # is not the body's; `betas_cover` times the covered share of the body predict's mesh shows)
    to_start = jnp.mean((betas - data["start_betas"]) ** 2)
    betas_p = jnp.mean(betas**2) + cfg.betas_cover * data["covered_body"] * to_start
    ht = h if table_verts is None else table_verts[::cfg.vertex_stride] @ data["normal"] + data["offset"]
    table = jnp.mean((jnp.maximum(-ht - cfg.table_margin, 0.0) / 0.01) ** 2)
    # contact: the lowest vertices of the current pose, their heights differentiated through the
    # translation only (`contact_verts`), so that resting on the table lifts or lowers the body, never bends it
    hc = contact_verts @ data["normal"] + data["offset"]  # every vertex: a subset misses the lowest
    low, low_idx = jax.lax.top_k(-sg(hc), cfg.contact_vertices)
    lowest = jnp.mean(hc[low_idx])
    contact = jnp.sqrt(1.0 + (jnp.maximum(lowest - cfg.contact_margin, 0.0) / 0.01) ** 2) - 1.0
    # and the other side: the trunk's lowest vertices may not sink more than `table_margin` into the table
    sunk, sink_idx = _sink_depth(hc, data["trunk"], cfg)
    sink = jnp.sqrt(1.0 + (sunk / 0.01) ** 2) - 1.0
    # facing: the head's forward axis against the table's normal, beside the facing head's estimate of the
    # frame; without gradients: it weighs the starts (supine against prone), it does not turn the head
    fac = jnp.dot(sg(head_forward), data["normal"]) / jnp.maximum(jnp.linalg.norm(head_forward), 1e-9)
    facing = data["facing_on"] * (fac - data["facing"]) ** 2  # 0 without a facing head (w_facing 0)
    terms = {"depth": depth, "cover": cover, "cover_rest": rest, "free_space": free, "free_head": free_head,
             "outline": outline, "outline_head": outline_head, "keypoints": kps, "pose": pose,
             "limits": limits, "betas": betas_p, "table": table, "contact": contact, "sink": sink, "facing": facing}
    # the vertices the fit holds at the table: the contact term's while it weighs, else the sink term's
    # (the trunk's lowest); -1 where neither does (nothing to draw)
    held = jnp.where(cfg.w_contact > 0, low_idx, jnp.where(cfg.w_sink > 0, sink_idx, -1))
    return terms, {"r2": r2, "e2": e2, "contact": held}


def _total(terms: dict, cfg: RefineConfig) -> jax.Array:
    return sum(getattr(cfg, "w_" + k) * terms[k] for k in TERMS)


def _violation(e, lim):
    return jnp.sum(jnp.maximum(lim[..., 0] - e, 0.0) ** 2 + jnp.maximum(e - lim[..., 1], 0.0) ** 2, -1)


def _euler_near_limits(R):
    """Body joints' rotations `[23, 3, 3]` -> Euler angles `[23, 3]`: of the two decompositions
    of each rotation, `(a, b, c)` and `(a + pi, pi - b, c + pi)`, the one nearer the joint limits."""
    lim = _limits()
    e1 = euler_from_matrix(R)
    wrap = lambda a: jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi  # noqa: E731
    e2 = jnp.stack([wrap(e1[:, 0] + jnp.pi), wrap(jnp.pi - e1[:, 1]), wrap(e1[:, 2] + jnp.pi)], -1)
    return jnp.where((_violation(e2, lim) < _violation(e1, lim))[:, None], e2, e1)


def _hypotheses(pred: dict, cfg: RefineConfig):
    """The starts: `root [Hn, 3, 3]`, `euler [Hn, 23, 3]`; the first is `predict`'s. Rotations
    about the body's long axis (pelvis to head, in the table's plane) through the root joint,
    then the same of the mirrored body."""
    poses = [pred["pose"]] + ([mirror_pose(pred["pose"])] if cfg.flips else [])
    j = pred["joints3d"]
    axis = j[smpl.SMPL_JOINT_NAMES.index("Head")] - j[0]
    n = pred["table_normal"]
    axis = axis - jnp.dot(axis, n) * n
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-6)
    roots, eulers = [], []
    for p in poses:
        R = axis_angle_to_matrix(p)
        e = _euler_near_limits(R[1:])
        for k in range(cfg.orientations):
            roots.append(axis_angle_to_matrix(axis * (2 * jnp.pi * k / cfg.orientations)) @ R[0])
            eulers.append(e)
    return jnp.stack(roots), jnp.stack(eulers)


def _posed(body, betas, root, euler, transl):
    rot = jnp.concatenate([root[None], _euler_to_matrix(euler)], 0)
    o = smpl.forward(body, betas, rot, transl)
    return o, rot


def _unpack(x, start):
    """Fitted variables -> (betas, rotation matrices [J, 3, 3], transl)."""
    root = start["root"] @ axis_angle_to_matrix(x["root"])
    rot = jnp.concatenate([root[None], _euler_to_matrix(x["euler"])], 0)
    return x["betas"], rot, x["transl"]


def _terms(x, start, data, body: smpl.BodyModel, cfg: RefineConfig, sigma):
    betas, rot, transl = _unpack(x, start)
    o = smpl.forward(body, betas, rot, transl)
    vc = jax.lax.stop_gradient(o.vertices - transl) + transl
    vt = None
    if cfg.table_gradient != "all":
        sg = jax.lax.stop_gradient
        lock = jnp.asarray(np.isin(body.joint_names, TABLE_LOCKED))
        vt = smpl.forward(body, sg(betas), jnp.where(lock[:, None, None], sg(rot), rot),
                          transl if cfg.table_gradient == "limbs_transl" else sg(transl)).vertices
    kp3 = smpl.keypoints(body, o)
    terms, res = _mesh_terms(o.vertices, kp3, x["euler"], start["euler"], betas, data, body, cfg, sigma, vc,
                             o.transforms[HEAD_JOINT, :3, 2], table_verts=vt)
    res = dict(res, pose=matrix_to_axis_angle(rot), betas=betas, transl=transl, vertices=o.vertices, joints3d=o.joints,
               keypoints3d=kp3)
    return terms, res


def _data(body, pred: dict, rgbd, K, table, head, facing, cfg: RefineConfig):
    depth = rgbd[..., 3]
    if table is None:
        coef = mattress_plane(depth, PredictConfig().plane_stride)
        normal, offset = plane_in_camera(coef, K, depth.shape)
    else:
        normal, offset = table
    inputs, smp = surface_inputs(rgbd, K, pred["box"], normal, offset, pred["vertices"], cfg.grid)
    pts, h, valid = smp["points"], smp["height"], smp["valid"]
    fg = valid & (h > cfg.fg_height) & (h < 1.0)
    if cfg.surfaces == "head":
        cls = jnp.argmax(surface_probs(head, inputs).reshape(-1, 3), -1)
    else:
        cls = jnp.where(fg, 1, 0)
    body_s = fg & (cls == 1)
    cover_s = valid & (cls == 2)
    cell_class = jnp.where(body_s, 1, jnp.where(cover_s, 2, 0))
    n = cfg.grid**2
    perm = jnp.asarray(np.random.default_rng(0).permutation(n).astype(np.int32))  # static: no key needed
    rank = jnp.sort(jnp.where(body_s[perm], jnp.arange(n), n))[:cfg.points]
    take = perm[jnp.minimum(rank, n - 1)]
    # the cover's thickness: where it lies on the mattress (outside the mesh, low)
    sil = inputs[..., 5].reshape(-1) > 0
    # each part's covered fraction under predict's mesh: the pose prior holds covered parts harder
    vcell, von = grid_cells(pred["vertices"], K, pred["box"], cfg.grid)
    vcls = jnp.where(von, cell_class[vcell], 0)
    lw = body.lbs_weights  # [V, J]
    seen = lw.T @ (vcls > 0).astype(lw.dtype)
    covered = jnp.where(seen > 1e-6, (lw.T @ (vcls == 2).astype(lw.dtype)) / jnp.maximum(seen, 1e-6), 0.0)
    flat = cover_s & ~sil & (h > -0.02) & (h < 0.08)
    nf = jnp.sum(flat)
    hs = jnp.sort(jnp.where(flat, h, jnp.inf))
    t_est = hs[jnp.clip(jnp.floor(cfg.thickness_quantile * (nf - 1)).astype(jnp.int32), 0, n - 1)]
    thick = jnp.where(cfg.estimate_thickness & (nf >= 16), jnp.maximum(t_est, cfg.cover_thickness),
                      cfg.cover_thickness)
    # the bound's cover height: the highest cover sample within `cover_window` cells, so that a mesh a
    # few centimetres off sideways is not pushed down where the cover falls away beside the body
    k = 2 * cfg.cover_window + 1
    ch = jnp.where(cover_s, h, -jnp.inf).reshape(cfg.grid, cfg.grid)
    ch = jax.lax.reduce_window(ch, -jnp.inf, jax.lax.max, (k, k), (1, 1), "SAME").reshape(-1)
    # free_head's own nearest depth only where its window differs (static): else free_space's, not made twice
    near_head = {} if cfg.free_head_window == cfg.free_window else {
        "near_depth_head": nearest_depth(depth, cfg.free_head_window)}
    return {"depth": depth, "near_depth": nearest_depth(depth, cfg.free_window), **near_head, "K": K,
            "points": pts[take],
            "facing": facing[0], "facing_on": facing[1],
            "cover_height": jnp.where(cover_s, ch, h),
            "valid": rank < n, "normal": normal, "offset": offset, "keypoints": pred["keypoints"],
            "confidence": pred["confidence"], "box": pred["box"], "cell_class": cell_class, "cell_height": h,
            "thickness": thick, "grid_points": pts, "covered": covered, "start_betas": pred["betas"],
            "covered_body": jnp.sum(vcls == 2) / jnp.maximum(jnp.sum(vcls > 0), 1), "trunk": trunk_mask(body),
            "head": head_mask(body)[::cfg.vertex_stride],
            "outline": distance_to_mask(((cell_class > 0) | ~valid).reshape(cfg.grid, cfg.grid))}


def _sigma(i, cfg: RefineConfig):
    frac = i / max(cfg.steps - 1, 1)
    return cfg.depth_sigma_start + (cfg.depth_sigma - cfg.depth_sigma_start) * jnp.minimum(2.0 * frac, 1.0)


def _rigid(body, betas, transl, root, euler, data, cfg: RefineConfig):
    """One hypothesis aligned rigidly: `(root', transl', loss)`."""
    o, _ = _posed(body, betas, root, euler, transl)
    v0, k0, j0, f0 = o.vertices, smpl.keypoints(body, o), o.joints[0], o.transforms[HEAD_JOINT, :3, 2]
    n0 = _subset_normals(v0, np.asarray(body.faces), cfg.vertex_stride)
    tx = optax.scale_by_adam()
    lrs = {"r": cfg.lr_root * 2.0, "t": cfg.lr_transl * 2.0}

    def loss(x):
        Rr = axis_angle_to_matrix(x["r"])
        v, k = (v0 - j0) @ Rr.T + j0 + x["t"], (k0 - j0) @ Rr.T + j0 + x["t"]
        vc = jax.lax.stop_gradient(v - x["t"]) + x["t"]
        vt = {"all": None, "limbs": jax.lax.stop_gradient(v), "limbs_transl": vc}[cfg.table_gradient]
        t, _ = _mesh_terms(v, k, euler, euler, betas, data, body, cfg, cfg.depth_sigma_start, vc, Rr @ f0, n0 @ Rr.T,
                           vt)
        return _total(t, cfg)

    def step(carry, _):
        x, opt = carry
        g = jax.grad(loss)(x)
        u, opt = tx.update(g, opt, x)
        return (jax.tree.map(lambda p, d, lr: p - lr * d, x, u, lrs), opt), None

    x0 = {"r": jnp.zeros(3), "t": jnp.zeros(3)}
    (x, _), _ = jax.lax.scan(step, (x0, tx.init(x0)), None, length=cfg.rigid_steps)
    return axis_angle_to_matrix(x["r"]) @ root, transl + x["t"], loss(x)


def _sink_depth(heights, trunk, cfg):
    """`(depth, idx)`: how far (metres, >= 0) the mean of the `contact_vertices` lowest trunk vertices'
    `heights [V]` lies below `-table_margin`, and those vertices `idx [contact_vertices]`, chosen
    without gradient."""
    _, idx = jax.lax.top_k(jnp.where(trunk, -jax.lax.stop_gradient(heights), -jnp.inf), cfg.contact_vertices)
    return jnp.maximum(-jnp.mean(heights[idx]) - cfg.table_margin, 0.0), idx


def _lifted(x, start, data, body, cfg):
    """The start `x` moved along the table's normal by `lift_start` x how far its trunk sinks (the
    `sink` term's depth: the mean height of the `contact_vertices` lowest trunk vertices, below
    `table_margin`); `lift_start` 0 leaves it as it is."""
    betas, rot, transl = _unpack(x, start)
    hc = smpl.forward(body, betas, rot, transl).vertices @ data["normal"] + data["offset"]
    sunk, _ = _sink_depth(hc, data["trunk"], cfg)
    return {**x, "transl": x["transl"] + cfg.lift_start * sunk * data["normal"]}


def start_kept(crit: ArrayLike, alt: ArrayLike, orientations: int, start_margin: ArrayLike,
               turn_margin: ArrayLike) -> jax.Array:
    """Which of the two fitted starts `refine` keeps: 0 (`predict`'s) or 1 (hypothesis `alt`).
    `crit [2]`: their final objectives (less the pose priors unless `select_on_pose`). The other
    start wins only below `(1 - start_margin)` x predict's, and below `(1 - start_margin -
    turn_margin)` x predict's when it is turned about the long axis (`alt` not a multiple of
    `orientations`; hypothesis `k + orientations * m` is turned by k steps, mirrored if m)."""
    crit = jnp.asarray(crit)
    margin = start_margin + jnp.where(jnp.asarray(alt) % orientations != 0, turn_margin, 0.0)
    return jnp.where(crit[1] < (1.0 - margin) * crit[0], 1, 0)


def _fit_one(body, pred: dict, rgbd, K, table, head, facing, cfg: RefineConfig):
    data = _data(body, pred, rgbd, K, table, head, facing, cfg)
    roots, eulers = _hypotheses(dict(pred, table_normal=data["normal"]), cfg)
    x_pred = {"root": jnp.zeros(3), "euler": eulers[0], "betas": pred["betas"], "transl": pred["transl"]}
    start_pred = {"root": roots[0], "euler": eulers[0]}
    lrs = {"root": cfg.lr_root, "euler": cfg.lr_pose, "betas": cfg.lr_betas if cfg.fit_betas else 0.0,
           "transl": cfg.lr_transl}
    tx = optax.chain(optax.scale_by_adam(), optax.scale_by_schedule(
        optax.cosine_decay_schedule(1.0, max(cfg.steps, 1), alpha=0.1)))

    def fit(x0, start):
        def loss(x, sigma):
            t, _ = _terms(x, start, data, body, cfg, sigma)
            return _total(t, cfg), t

        def step(carry, i):
            x, opt = carry
            sigma = _sigma(i, cfg)
            (l, t), g = jax.value_and_grad(loss, has_aux=True)(x, sigma)
            u, opt = tx.update(g, opt, x)
            x = jax.tree.map(lambda p, d, lr: p - lr * d, x, u, lrs)
            return (x, opt), (l, sigma)

        x1 = _lifted(x0, start, data, body, cfg)
        (x, _), (curve, sigmas) = jax.lax.scan(step, (x1, tx.init(x1)), jnp.arange(cfg.steps, dtype=jnp.float32))
        # the start and the fitted result through one (vmapped) evaluation: the terms before and after,
        # the residuals and the mesh (one copy of the objective's graph instead of several)
        ends, res = jax.vmap(lambda xi: _terms(xi, start, data, body, cfg, cfg.depth_sigma))(
            jax.tree.map(lambda a, b: jnp.stack([a, b]), x0, x))
        ends = {**ends, "total": _total(ends, cfg)}
        before, after = (jax.tree.map(lambda a, i=i: a[i], ends) for i in (0, 1))
        return curve, sigmas, after, before, jax.tree.map(lambda a: a[1], res)

    if cfg.hypotheses > 1:
        # every hypothesis aligned rigidly; predict's start and the best of the others are then fitted
        # in full, and the lower final objective (less the pose priors, unless select_on_pose) wins
        r_h, t_h, l_h = jax.vmap(lambda r, e: _rigid(body, pred["betas"], pred["transl"], r, e, data, cfg))(roots,
                                                                                                          eulers)
        alt = 1 + jnp.argmin(l_h[1:])
        x0s = jax.tree.map(lambda a, b: jnp.stack([a, b]), x_pred,
                           {"root": jnp.zeros(3), "euler": eulers[alt], "betas": pred["betas"], "transl": t_h[alt]})
        starts = jax.tree.map(lambda a, b: jnp.stack([a, b]), start_pred, {"root": r_h[alt], "euler": eulers[alt]})
        curves, sigmass, fit_terms, befores, ress = jax.vmap(fit)(x0s, starts)
        finals = fit_terms["total"]
        # each start's pose prior is centred on that start: without it, the starts are compared on the
        # terms they share (the data, the table, the limits and the betas prior); the other start wins
        # only by more than `start_margin` of predict's, one turned about the long axis (index not a
        # multiple of orientations) by `turn_margin` more (every term is >= 0)
        crit = finals if cfg.select_on_pose else finals - cfg.w_pose * fit_terms["pose"]
        k = start_kept(crit, alt, cfg.orientations, cfg.start_margin, cfg.turn_margin)
        best = jnp.where(k == 0, 0, alt)
        curve, sigmas, after, res = jax.tree.map(lambda a: a[k], (curves, sigmass, fit_terms, ress))
        before = jax.tree.map(lambda a: a[0], befores)  # predict's start (the first), as it came
    else:
        l_h, best = jnp.zeros(1), jnp.int32(0)
        curve, sigmas, after, before, res = fit(x_pred, start_pred)
        fit_terms, ress = jax.tree.map(lambda a: a[None], (after, res))
        finals = fit_terms["total"]
    out = dict(pred)
    out.update({f: res[f] for f in ("pose", "betas", "transl", "vertices", "joints3d", "keypoints3d")})
    vw = data["valid"].astype(jnp.float32)
    nb = jnp.sum(vw)
    q_depth = jnp.sum((res["r2"] < cfg.quality_depth**2) * vw) / jnp.maximum(nb, 1.0)
    cw = pred["confidence"]
    q_kp = jnp.sum((res["e2"] < cfg.quality_px**2) * cw) / jnp.maximum(jnp.sum(cw), 1e-6)
    quality = jnp.where(nb > 0, 0.5 * (q_depth + q_kp), q_kp)

    aux = {"before": before, "after": after,
           "curve": curve, "sigma": sigmas, "points": nb, "hypothesis": best, "hypothesis_loss": l_h,
           "fit_loss": finals, "fit_terms": fit_terms, "fit_keypoints3d": ress["keypoints3d"],
           "quality": quality, "quality_depth": q_depth, "covered": data["covered"], "covered_body": data["covered_body"], "quality_keypoints": q_kp, "thickness": data["thickness"],
           "surface": data["cell_class"], "samples": data["grid_points"], "contact": res["contact"],
           "table_normal": data["normal"], "table_offset": data["offset"], "facing": data["facing"]}
    return out, aux


TRACES = {"refine": 0}

# RefineConfig's real-valued fields (weights, learning rates, kernels, margins): arguments of the
# jitted fit, so that a weight sweep (`experiments/tune_refine.py`) compiles once; the rest (counts,
# switches, modes) shape the computation and are static
VALUE_FIELDS = tuple(f.name for f in dataclasses.fields(RefineConfig) if f.type in (float, "float"))


class _Settings:
    """A RefineConfig inside the jit: its `VALUE_FIELDS` from `values` (traced scalars), every
    other field and property from the static config."""

    def __init__(self, static: RefineConfig, values: dict):
        self._static, self._values = static, values

    def __getattr__(self, name):
        values = self.__dict__["_values"]
        return values[name] if name in values else getattr(self.__dict__["_static"], name)


def _split_config(cfg: RefineConfig) -> tuple[dict, RefineConfig]:
    """`cfg` -> `(values {field: f32 scalar}, static)`: the static part with every value field set
    to 0.5 (a value each field's check accepts, never read inside the fit: `_Settings` answers
    those names from `values`), so that configs differing only in values share one compile."""
    values = {f: jnp.float32(getattr(cfg, f)) for f in VALUE_FIELDS}
    return values, dataclasses.replace(cfg, **{f: 0.5 for f in VALUE_FIELDS})


def _refine_impl(body, pred: dict, rgbd, K, table, head, facing, values, static: RefineConfig):
    TRACES["refine"] += 1
    cfg = _Settings(static, values)
    tab_axis = None if table is None else (0, 0)
    return jax.vmap(_fit_one, in_axes=(None, 0, 0, 0, tab_axis, None, 0, None))(body, pred, rgbd, K, table, head,
                                                                               facing, cfg)


_refine_batch = jit(_refine_impl, static_argnums=(8,))


@jit
def _facing_estimates(facer: FacingHead, rgbd, keypoints):
    """The facing head on each frame's head crop: `rgbd [B, H, W, 4]`, `keypoints [B, K, 2]` -> `[B]`."""
    return facing_of(facer, jax.vmap(lambda x, k: head_crop(x, k, facer.size))(rgbd, keypoints))


def refine_loss(model: smpl.BodyModel, prediction: Prediction, rgbd: ArrayLike, intrinsics: ArrayLike | None = None,
                config: RefineConfig = RefineConfig(), table: Any = None, surface_head: Any = None,
                facing_head: Any = None, facing: ArrayLike | None = None) -> dict:
    """The objective's terms `{name: [B]}` (and `total`) at `prediction`, without fitting."""
    _, aux = refine(model, prediction, rgbd, intrinsics, dataclasses.replace(config, steps=0, orientations=1,
                                                                             flips=False), table, surface_head,
                    facing_head, facing)
    return aux["before"]


def _resolve_head(value, cls, loader, default: str, what: str):
    """`refine`'s `surface_head=` / `facing_head=`: an instance of `cls`, or a name or path for
    `loader` (None: the shipped `default`)."""
    if value is None or isinstance(value, (str, Path)):
        return loader(value or default)
    if isinstance(value, cls):
        return value
    raise ValueError(f"refine: {what} must be a {cls.__name__}, a name or a path, got {type(value).__name__}")


def refine(model: smpl.BodyModel | PredictParams, prediction: Prediction, rgbd: ArrayLike,
           intrinsics: ArrayLike | None = None, config: RefineConfig = RefineConfig(),
           table: Any = None, surface_head: Any = None, facing_head: Any = None,
           facing: ArrayLike | None = None) -> tuple[Prediction, dict]:
    """Fit SMPL to the depth (module docstring), starting from `prediction`.

    `model`: the body model `predict` used (`params.body`; a `PredictParams` is accepted).
    `prediction`: `predict`'s output, one frame or a batch. `rgbd [H, W, 4]` / `[B, H, W, 4]`
    and `intrinsics [3, 3]` / `[B, 3, 3]` as `predict` takes them (default SLP's K). `table`:
    a `geometry.TablePlane` (a calibration), or a list of one per frame, for the table
    term and the depth's table cut; default: each frame's own mattress fit. `surface_head`:
    an `infer.surfaces.SurfaceHead` or the name or path of one (default the shipped
    `surface-small`), used when `config.surfaces == "head"`. `facing_head`: an
    `infer.facing.FacingHead` or the name or path of one (default the shipped `facing-small`),
    used when `config.w_facing > 0` and no `facing` is given. `facing`: the caller's own estimate of
    which way each patient faces, one number or one a frame `[B]` in [-1, 1] (1 face up, -1 face
    down: a supine or prone patient position from the scanner), instead of the facing head's;
    weighted by `config.w_facing` like the head's.

    Returns `(refined, aux)`: a `Prediction` with pose, betas, transl, vertices, joints3d and
    keypoints3d refitted (the 2D keypoints, score, box are `predict`'s), and `aux` with the
    loss terms `before` and `after` (`{name: [B]}`, plus `total`), the total per step
    `curve [B, steps]`, the kernel's `sigma [B, steps]`, the number of body samples used
    `points [B]`, the hypotheses' rigid losses `hypothesis_loss [B, Hn]` and the chosen
    `hypothesis [B]` (0 is `predict`'s; `k + orientations * m`: rotated by k * 360 / orientations
    degrees, mirrored if m = 1), the fitted starts' final objectives `fit_loss [B, F]`, terms
    `fit_terms {name: [B, F]}` and keypoints `fit_keypoints3d [B, F, K, 3]` (F = 2, `predict`'s
    start first, or 1 without hypotheses), the fit's `quality [B]` (and `quality_depth`, `quality_keypoints`),
    the covered share of each part `covered [B, J]` and of the body `covered_body [B]`, the cover
    `thickness [B]` used, the grid's classes `surface [B, G*G]` (0 other, 1 body,
    2 cover) and camera-frame `samples [B, G*G, 3]`, the vertices held at the table
    `contact [B, contact_vertices]` (the `contact` term's lowest vertices while `w_contact` > 0, else
    the `sink` term's lowest trunk vertices; -1 where neither term weighs), the table plane `table_normal [B, 3]`,
    `table_offset [B]`, and the facing estimate used `facing [B]` (the caller's, else the
    head's; 0 when neither is used)."""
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
    head = None
    if config.surfaces == "head":
        head = _resolve_head(surface_head, SurfaceHead, load_surface_head, "surface-small", "surface_head")
        if head.grid != config.grid:
            raise ValueError(f"refine: the surface head was trained on a {head.grid} x {head.grid} grid, the config's "
                             f"grid is {config.grid}")
    if facing is not None:
        f = np.asarray(facing, np.float32)
        f = np.broadcast_to(f, (B,)) if f.ndim == 0 else f
        if f.shape != (B,) or not np.all(np.isfinite(f)) or np.any(np.abs(f) > 1):
            raise ValueError(f"refine: facing must be one number in [-1, 1] (1 face up, -1 face down) or one a "
                             f"frame [{B}], got shape {np.shape(facing)}"
                             + (f", range [{f.min():.3g}, {f.max():.3g}]" if f.size else ""))
        est = (jnp.asarray(f), jnp.ones(B, jnp.float32))
    elif config.w_facing > 0:
        facer = _resolve_head(facing_head, FacingHead, load_facing_head, "facing-small", "facing_head")
        est = (_facing_estimates(facer, x, jnp.asarray(pred["keypoints"], jnp.float32)), jnp.ones(B, jnp.float32))
    else:
        est = (jnp.zeros(B, jnp.float32), jnp.zeros(B, jnp.float32))
    pred = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), pred)
    out, aux = _refine_batch(body, pred, x, K, tab, head, est, *_split_config(config))
    res = Prediction(**out)
    if not batched:
        res = jax.tree.map(lambda a: a[0], res)
        aux = jax.tree.map(lambda a: a[0], aux)
    return res, aux
