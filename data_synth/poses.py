"""Lying patient poses: a sampler with joint limits, and loaders for real pose banks.

Shapes: J = 24 SMPL joints; poses are axis-angle `[J, 3]` (one) or `[N, J, 3]`.

Frames. SMPL's body frame is Y up, facing +Z, left = +X; each joint's local
frame is aligned with it in the rest (T-)pose. The *table frame* used here
is also Y up (the table surface is the plane y = 0), with the table's long
axis along Z: a supine patient has the head towards -Z and the face up (+Y).

Joint rotations are sampled as intrinsic Euler angles `R = Rx(a) Ry(b) Rz(c)`
in each joint's local frame, inside per-joint limits (`JOINT_LIMITS`, left
side; the right side mirrors it), then turned into axis-angle.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from data_synth.rng import Draws
from smpl.model import SMPL_JOINT_NAMES as NAMES
from smpl.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["JOINT_LIMITS", "LYING", "ARMS", "LEGS", "euler_to_matrix", "joint_limits", "load_amass",
           "load_pose_bank", "sample_pose", "on_table", "lying_pose"]

_J = {n: i for i, n in enumerate(NAMES)}

# Left-side (and midline) limits, radians, intrinsic XYZ Euler angles (lo, hi) per axis.
# x: flexion/extension (about the left-right axis), y: about the vertical axis,
# z: about the front-back axis (abduction for limbs, lateral bend for the spine).
JOINT_LIMITS = {
    "Pelvis": ((-np.pi, np.pi),) * 3,  # the root: any orientation
    "L_Hip": ((-2.2, 0.5), (-0.6, 0.6), (-0.5, 1.0)),
    "L_Knee": ((0.0, 2.4), (-0.1, 0.1), (-0.1, 0.1)),
    "L_Ankle": ((-0.6, 0.8), (-0.4, 0.4), (-0.3, 0.3)),
    "L_Foot": ((-0.3, 0.3), (-0.2, 0.2), (-0.2, 0.2)),
    "Spine1": ((-0.4, 0.4), (-0.4, 0.4), (-0.3, 0.3)),
    "Spine2": ((-0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3)),
    "Spine3": ((-0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3)),
    "Neck": ((-0.6, 0.6), (-0.8, 0.8), (-0.4, 0.4)),
    "Head": ((-0.5, 0.5), (-0.8, 0.8), (-0.4, 0.4)),
    "L_Collar": ((-0.2, 0.2), (-0.3, 0.3), (-0.3, 0.4)),
    "L_Shoulder": ((-1.5, 1.5), (-1.6, 1.0), (-1.6, 1.6)),
    "L_Elbow": ((-1.2, 1.2), (-2.5, 0.0), (-0.2, 0.2)),
    "L_Wrist": ((-0.8, 0.8), (-0.6, 0.6), (-0.8, 0.8)),
    "L_Hand": ((-0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3)),
}


def joint_limits() -> np.ndarray:
    """`[J, 3, 2]` (lo, hi) for every joint; right = mirrored left (y and z negated)."""
    out = np.zeros((24, 3, 2))
    for name, i in _J.items():
        if name in JOINT_LIMITS:
            out[i] = JOINT_LIMITS[name]
        else:  # R_*: mirror of L_*
            lim = np.array(JOINT_LIMITS["L_" + name[2:]])
            out[i] = lim
            out[i, 1:] = -lim[1:, ::-1]
    return out


def _mirror(r: dict) -> dict:
    """Left-side ranges -> right side."""
    out = {}
    for k, v in r.items():
        v = np.array(v, float)
        if k.startswith("L_"):
            m = v.copy()
            m[1:] = -v[1:, ::-1]
            out["R_" + k[2:]] = m
        out[k] = v
    return out


# Poses per category: ranges (lo, hi) for x, y, z of the joints the category
# sets; everything else gets small variations around zero.
LYING = ("supine", "left_lateral", "right_lateral", "prone")
ARMS = ("by_side", "on_chest", "on_belly", "above_head", "on_pelvis")
LEGS = ("straight", "bent", "crossed", "knees_up")

_ARM_RANGES = {
    "by_side": {"L_Shoulder": ((-0.3, 0.3), (-0.3, 0.2), (-1.5, -1.1)), "L_Elbow": ((-0.2, 0.2), (-0.4, 0.0), (0, 0))},
    "on_chest": {"L_Shoulder": ((-0.3, 0.3), (-1.0, -0.6), (-1.3, -0.9)), "L_Elbow": ((-0.3, 0.3), (-2.3, -1.8), (0, 0))},
    "on_belly": {"L_Shoulder": ((-0.3, 0.3), (-0.7, -0.4), (-1.4, -1.1)), "L_Elbow": ((-0.3, 0.3), (-1.8, -1.3), (0, 0))},
    "above_head": {"L_Shoulder": ((-0.5, 0.5), (-0.4, 0.2), (0.9, 1.5)), "L_Elbow": ((-0.3, 0.3), (-1.4, -0.3), (0, 0))},
    "on_pelvis": {"L_Shoulder": ((-0.3, 0.3), (-0.5, -0.2), (-1.3, -1.0)), "L_Elbow": ((-0.3, 0.3), (-1.2, -0.7), (0, 0))},
}
_LEG_RANGES = {
    "straight": {"L_Hip": ((-0.1, 0.1), (-0.2, 0.2), (0.0, 0.15)), "L_Knee": ((0.0, 0.1), (0, 0), (0, 0))},
    "bent": {"L_Hip": ((-0.6, -0.2), (-0.2, 0.3), (0.0, 0.3)), "L_Knee": ((0.4, 1.1), (0, 0), (0, 0))},
    "crossed": {"L_Hip": ((-0.15, 0.05), (-0.2, 0.2), (-0.3, -0.15)), "L_Knee": ((0.0, 0.2), (0, 0), (0, 0))},
    "knees_up": {"L_Hip": ((-1.4, -0.9), (-0.2, 0.2), (0.0, 0.25)), "L_Knee": ((1.4, 2.1), (0, 0), (0, 0))},
}
# Prone: the hands cannot lie under the body and the knees cannot be drawn up into the mattress, so those
# categories are not drawn prone (their probability is set to 0 and the others renormalised); the hips stay
# near neutral (flexion drives the knees into the mattress) and the feet are plantarflexed, resting on their
# backs rather than standing on their toes (`data_synth.support`: with the supine ranges the trunk of 91% of
# prone bodies floated more than 10 cm, above a hand or the toes).
_PRONE_ARMS = ("by_side", "above_head")
_PRONE_LEGS = ("straight", "bent", "crossed")
_NAN = (np.nan, np.nan)  # the category's range kept on that axis
_PRONE_RANGES = {"L_Hip": ((-0.1, 0.15), _NAN, _NAN), "L_Ankle": ((0.55, 0.8), _NAN, _NAN)}
_BASE_RANGE = 0.08  # +- radians on joints no category sets
_HEAD_TURN = 0.7  # +- yaw of neck + head


def _range_table(ranges_by_cat: dict, cats: tuple[str, ...]) -> np.ndarray:
    """[C, J, 3, 2] ranges, NaN where the category does not set a joint."""
    t = np.full((len(cats), 24, 3, 2), np.nan)
    for c, name in enumerate(cats):
        for joint, r in _mirror(ranges_by_cat[name]).items():
            t[c, _J[joint]] = r
    return t


_ARM_TABLE = _range_table(_ARM_RANGES, ARMS)
_LEG_TABLE = _range_table(_LEG_RANGES, LEGS)


_PRONE_TABLE = _range_table({"prone": _PRONE_RANGES}, ("prone",))[0]  # [J, 3, 2], NaN: the category's range
_PRONE_ARM_MASK = np.array([a in _PRONE_ARMS for a in ARMS], float)
_PRONE_LEG_MASK = np.array([g in _PRONE_LEGS for g in LEGS], float)
_LEFT = np.array([n.startswith("L_") for n in NAMES])
_RIGHT = np.array([n.startswith("R_") for n in NAMES])


def euler_to_matrix(angles: ArrayLike) -> jax.Array:
    """Intrinsic XYZ Euler angles `[..., 3]` -> `[..., 3, 3]`: `Rx(a) @ Ry(b) @ Rz(c)`."""
    a = jnp.asarray(angles)
    e = jnp.eye(3, dtype=a.dtype)
    rx = axis_angle_to_matrix(a[..., 0:1] * e[0])
    ry = axis_angle_to_matrix(a[..., 1:2] * e[1])
    rz = axis_angle_to_matrix(a[..., 2:3] * e[2])
    return rx @ ry @ rz


def _lying_orientation(cat: jax.Array) -> jax.Array:
    """Root rotation (body frame -> table frame) for each LYING category. [3, 3]."""
    sup = axis_angle_to_matrix(jnp.array([-np.pi / 2, 0.0, 0.0]))
    prone = axis_angle_to_matrix(jnp.array([0.0, 0.0, np.pi])) @ sup  # face down, head still at -Z
    roll_l = axis_angle_to_matrix(jnp.array([0.0, 0.0, np.pi / 2])) @ sup  # about the table's long axis
    roll_r = axis_angle_to_matrix(jnp.array([0.0, 0.0, -np.pi / 2])) @ sup
    return jnp.stack([sup, roll_l, roll_r, prone])[cat]


def sample_pose(key: jax.Array, lying_probs=(0.6, 0.15, 0.15, 0.1), arm_probs=(0.35, 0.15, 0.15, 0.15, 0.2),
                leg_probs=(0.5, 0.25, 0.1, 0.15), max_yaw: float = 0.15, max_tilt: float = 0.08) -> dict:
    """One lying pose on the table.

    Args:
      key: a `jax.random` key.
      lying_probs, arm_probs, leg_probs: category probabilities, in the order
        of `LYING`, `ARMS`, `LEGS` (arms are drawn per side, with a 70% chance
        that the right arm copies the left's category). A prone pose draws
        only `_PRONE_ARMS` and `_PRONE_LEGS` (the others' probabilities set to
        0), with its hips near neutral and its feet plantarflexed.
      max_yaw: +- radians of rotation about the vertical axis on the table.
      max_tilt: +- radians of roll/pitch jitter of the whole body.

    Returns a dict: `pose [J, 3]` axis-angle (joint 0 = orientation in the table
    frame), `rotmat [J, 3, 3]` the same as matrices, `euler [J, 3]` the local joint angles it was made from (row 0
    unused), `lying`, `arms_left`, `arms_right`, `legs` category indices.
    """
    for name, p, mask, cats in (("arm_probs", arm_probs, _PRONE_ARM_MASK, _PRONE_ARMS),
                                ("leg_probs", leg_probs, _PRONE_LEG_MASK, _PRONE_LEGS)):
        if not isinstance(p, jax.core.Tracer) and not np.sum(np.asarray(p, float) * mask) > 0:
            raise ValueError(f"sample_pose: {name} {p} gives no probability to the categories a prone pose may "
                             f"take ({', '.join(cats)})")
    d = Draws(key, 81)  # one threefry call for every draw (see data_synth.rng)
    lying = d.choice(lying_probs)
    prone = lying == LYING.index("prone")
    arm_p = jnp.asarray(arm_probs, d.dtype)
    arm_p = jnp.where(prone, arm_p * _PRONE_ARM_MASK, arm_p)
    leg_p = jnp.asarray(leg_probs, d.dtype)
    leg_p = jnp.where(prone, leg_p * _PRONE_LEG_MASK, leg_p)
    arm_l = d.choice(arm_p)
    arm_r = jnp.where(d.bernoulli(0.7), arm_l, d.choice(arm_p))
    legs = d.choice(leg_p)
    lim = jnp.asarray(joint_limits())
    arm_t, leg_t = jnp.asarray(_ARM_TABLE), jnp.asarray(_LEG_TABLE)
    rng = jnp.where(jnp.asarray(_LEFT)[:, None, None], arm_t[arm_l], arm_t[arm_r])
    rng = jnp.where(jnp.isnan(rng), leg_t[legs], rng)
    base = jnp.broadcast_to(jnp.array([-_BASE_RANGE, _BASE_RANGE]), (24, 3, 2))
    rng = jnp.where(jnp.isnan(rng), base, rng)
    # crossed legs: only the left leg crosses over; the right stays straight-ish
    rng = jnp.where((legs == LEGS.index("crossed")) & jnp.asarray(_RIGHT)[:, None, None]
                    & (jnp.arange(24) != _J["R_Shoulder"])[:, None, None]
                    & (jnp.arange(24) != _J["R_Elbow"])[:, None, None],
                    base, rng)
    prone_t = jnp.asarray(_PRONE_TABLE)
    rng = jnp.where(prone & ~jnp.isnan(prone_t), prone_t, rng)
    u = d.take((24, 3))
    ang = rng[..., 0] + u * (rng[..., 1] - rng[..., 0])
    # head turned: yaw shared by neck and head
    turn = d.uniform((), -_HEAD_TURN, _HEAD_TURN)
    ang = ang.at[_J["Neck"], 1].add(0.4 * turn).at[_J["Head"], 1].add(0.6 * turn)
    ang = jnp.clip(ang, lim[..., 0], lim[..., 1])  # keep within the joint limits
    rot = euler_to_matrix(ang)
    yaw = d.uniform((), -max_yaw, max_yaw)
    tilt = d.uniform((2,), -max_tilt, max_tilt)
    assert d.used == 81
    jitter = axis_angle_to_matrix(jnp.array([tilt[0], yaw, tilt[1]]))
    root = jitter @ _lying_orientation(lying)
    rot = rot.at[0].set(root)
    return dict(pose=matrix_to_axis_angle(rot), rotmat=rot, euler=ang.at[0].set(0.0), lying=lying,
                arms_left=arm_l, arms_right=arm_r, legs=legs)


def on_table(key: jax.Array, pose: ArrayLike, max_yaw: float = 0.15, max_tilt: float = 0.08) -> jax.Array:
    """A bank pose `[J, 3]` (any global orientation) put on the table: its joint
    rotations are kept, its global orientation replaced by a sampled supine or
    lateral one (60/20/20) with yaw and tilt jitter."""
    pose = jnp.asarray(pose).reshape(24, 3)
    d = Draws(key, 4)
    cat = d.choice(jnp.array([0.6, 0.2, 0.2]))
    yaw = d.uniform((), -max_yaw, max_yaw)
    tilt = d.uniform((2,), -max_tilt, max_tilt)
    root = axis_angle_to_matrix(jnp.array([tilt[0], yaw, tilt[1]])) @ _lying_orientation(cat)
    return pose.at[0].set(matrix_to_axis_angle(root))


def load_amass(path: str | os.PathLike) -> np.ndarray:
    """An AMASS `.npz` (`poses [N, 156]`, SMPL-H) -> SMPL poses `[N, 24, 3]`
    (the 22 body joints, zero hands)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"AMASS file not found: {path}")
    with np.load(path, allow_pickle=False) as d:
        if "poses" not in d.files:
            raise ValueError(f"{path}: not an AMASS motion file: no 'poses' key (keys: {sorted(d.files)})")
        poses = np.asarray(d["poses"], np.float32)
    if poses.ndim != 2 or poses.shape[1] < 66:
        raise ValueError(f"{path}: 'poses' has shape {poses.shape}, expected (N, 156) (SMPL-H) or (N, >= 66)")
    out = np.concatenate([poses[:, :66], np.zeros((len(poses), 6), np.float32)], axis=1)
    return _check_bank(out.reshape(-1, 24, 3), path)


def load_pose_bank(path: str | os.PathLike) -> np.ndarray:
    """A STRAPS-style `.npz` (`poses [N, 72]`) or an AMASS `.npz` -> `[N, 24, 3]`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose bank not found: {path}")
    with np.load(path, allow_pickle=False) as d:
        if "poses" not in d.files:
            raise ValueError(f"{path}: no 'poses' key (keys: {sorted(d.files)})")
        shape = d["poses"].shape
    if len(shape) == 2 and shape[1] == 72:
        with np.load(path, allow_pickle=False) as d:
            return _check_bank(np.asarray(d["poses"], np.float32).reshape(-1, 24, 3), path)
    return load_amass(path)


def _check_bank(poses: np.ndarray, path) -> np.ndarray:
    if len(poses) == 0:
        raise ValueError(f"{path}: the pose bank is empty")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{path}: the poses contain NaN or Inf")
    return poses


def lying_pose() -> np.ndarray:
    """A fixed supine pose on a table (Y up) for pictures: body along -Z, face up, arms down by
    the sides, knees slightly bent, head turned a little. `[24, 3]` axis-angle."""
    p = np.zeros((24, 3))
    p[0] = [-np.pi / 2, 0, 0]
    p[_J["L_Shoulder"]] = [0, 0, -1.2]
    p[_J["R_Shoulder"]] = [0, 0, 1.2]
    p[_J["L_Elbow"]] = [0, -0.3, 0]
    p[_J["R_Elbow"]] = [0, 0.3, 0]
    p[_J["L_Hip"]] = [-0.25, 0, 0.05]
    p[_J["R_Hip"]] = [-0.25, 0, -0.05]
    p[_J["L_Knee"]] = [0.45, 0, 0]
    p[_J["R_Knee"]] = [0.45, 0, 0]
    p[_J["Head"]] = [0, 0.35, 0]
    return p
