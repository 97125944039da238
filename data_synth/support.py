"""How a synthetic patient rests on the mattress: the trunk's support gap.

A lying patient rests on the trunk (the back, the front, or the side). The *support gap* of a
posed body is the height of the trunk's lowest vertex above the body's lowest vertex, along the
table's vertical (+Y), in metres. The trunk is every vertex with at least half of its skinning
weight on the pelvis and the three spine joints. A body resting on its trunk has a gap of 0. A lateral
patient rests partly on the shoulder, so its gap is a few centimetres. When the lowest vertex is
a hand under the body or the toes of a prone patient, the trunk floats.

`data_synth.scene.sample_scene` draws a frame's pose until its gap is within
`SceneConfig.max_support_gap` for its lying class (`pose_tries` draws);
`data_synth.scene_support` measures the gaps of sampled scenes. Letters: V vertices, J joints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from smpl.model import SMPL_JOINT_NAMES

__all__ = ["TRUNK_JOINTS", "trunk_vertices", "support_gap", "vertex_support_gap", "dominant_joint"]

TRUNK_JOINTS = ("Pelvis", "Spine1", "Spine2", "Spine3")


def dominant_joint(model: smpl.BodyModel):
    """`[V]` each vertex's dominant skinning joint (its largest weight). In numpy when the weights
    are concrete (a model closed over by a jit: XLA's constant folding took 8-10 s to evaluate the
    argmax), traced otherwise."""
    w = _weights(model)
    if isinstance(w, jax.core.Tracer):
        return jnp.argmax(w, axis=1)
    return np.asarray(w).argmax(1)


def _weights(model: smpl.BodyModel):
    w = model.lbs_weights
    if w.ndim != 2 or w.shape[1] != len(SMPL_JOINT_NAMES):
        raise ValueError(f"the model's lbs_weights must be [V, {len(SMPL_JOINT_NAMES)}] (SMPL's joints), "
                         f"got {tuple(w.shape)}")
    return w


def trunk_vertices(model: smpl.BodyModel) -> jax.Array:
    """`[V]` bool: the vertices with at least half of their skinning weight on `TRUNK_JOINTS`. A
    sum, not an argmax: under a jit that closes over the model, XLA constant-folds it at once
    (the argmax over the joints took it 8 s)."""
    w = jnp.asarray(_weights(model))
    ids = np.array([SMPL_JOINT_NAMES.index(n) for n in TRUNK_JOINTS])
    return jnp.sum(w[:, ids], 1) >= 0.5


def _check_finite(name: str, x) -> None:
    """A concrete input with a NaN or an infinity is refused (traced ones cannot be looked at)."""
    if not isinstance(x, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name}: must be finite, got {int(np.sum(~np.isfinite(np.asarray(x))))} NaN/inf values")


def vertex_support_gap(model: smpl.BodyModel, vertices: ArrayLike) -> jax.Array:
    """The support gap of posed `vertices [..., V, 3]` (table frame, Y up): `[...]`."""
    n_v = model.lbs_weights.shape[0]
    if jnp.ndim(vertices) < 2 or jnp.shape(vertices)[-2:] != (n_v, 3):
        raise ValueError(f"vertex_support_gap: vertices must be [..., {n_v}, 3] (the model's vertices), "
                         f"got shape {jnp.shape(vertices)}")
    _check_finite("vertex_support_gap: vertices", vertices)
    v = jnp.asarray(vertices)[..., 1]
    trunk = trunk_vertices(model)
    return jnp.min(jnp.where(trunk, v, jnp.inf), -1) - jnp.min(v, -1)


def support_gap(model: smpl.BodyModel, betas: ArrayLike, pose: ArrayLike) -> jax.Array:
    """The trunk's support gap, metres, of bodies `betas [..., S]`, `pose [..., J, 3]` posed in
    the table frame (Y up): `[...]`. Translation-invariant. Shapes are checked by `smpl.forward`."""
    _check_finite("support_gap: betas", betas)
    _check_finite("support_gap: pose", pose)
    return vertex_support_gap(model, smpl.forward(model, betas, pose).vertices)
