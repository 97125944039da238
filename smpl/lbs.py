"""SMPL forward pass: shape and pose blend shapes, kinematic chain, skinning.

Letters used in shapes: `...` any leading (batch) dims, V vertices,
J joints, S shape coefficients (S' <= S given), P = 9 (J - 1).

All functions are pure and compose with `jax.jit`, `jax.vmap` and
`jax.grad`; the model is an ordinary argument. `forward` and `joints` are
jitted already (one compile per input shape when called eagerly; inside an
outer `jit` they are inlined).
Leading dims of `betas`, `pose` and `transl` broadcast against each other.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from smpl.model import BodyModel
from smpl.ops import materialise
from smpl.rotations import rodrigues, axis_angle_to_matrix

__all__ = ["Output", "forward", "joints", "joints_and_keypoints", "keypoint_names", "keypoints", "pose_to_matrices", "rest_joints"]


class Output(NamedTuple):
    """What `forward` returns.

    vertices   [..., V, 3]    posed vertices (+ transl).
    joints     [..., J, 3]    posed joints (+ transl).
    transforms [..., J, 4, 4] world transform of each joint: rotation = the
               joint's global orientation, translation = its posed position.
               The skinning transform of joint j is
               `transforms[j] @ [[I, -rest_joint_j], [0, 1]]`.
    """

    vertices: jax.Array
    joints: jax.Array
    transforms: jax.Array


def _float_dtype(*xs) -> jnp.dtype:
    return jnp.result_type(*xs, jnp.result_type(float))


def pose_to_matrices(pose: ArrayLike, num_joints: int) -> jax.Array:
    """`pose` as `[..., J, 3]` or `[..., J*3]` axis-angle, or `[..., J, 3, 3]` matrices -> `[..., J, 3, 3]`."""
    pose = jnp.asarray(pose)
    J = num_joints
    kind = _pose_kind(pose, J)
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(_float_dtype(pose))
    if kind == "matrix":
        return pose
    if kind == "flat":
        pose = pose.reshape(pose.shape[:-1] + (J, 3))
    return axis_angle_to_matrix(pose)


def _check_betas(model: BodyModel, betas: ArrayLike) -> jax.Array:
    betas = jnp.asarray(betas)
    S = model.num_betas
    if betas.ndim < 1 or betas.shape[-1] > S:
        raise ValueError(f"betas: expected shape [..., S'] with S' <= {S} (the model's shape "
                         f"coefficients); got {tuple(betas.shape)}")
    return betas


def _check_transl(transl) -> jax.Array | None:
    if transl is None:
        return None
    transl = jnp.asarray(transl)
    if transl.ndim < 1 or transl.shape[-1] != 3:
        raise ValueError(f"transl: expected shape [..., 3], got {tuple(transl.shape)}")
    return transl


def rest_joints(model: BodyModel, betas: ArrayLike) -> jax.Array:
    """Rest (T-pose) joints for `betas [..., S']` -> `[..., J, 3]`, without touching the vertices."""
    betas = _check_betas(model, betas)
    s = betas.shape[-1]
    dtype = _float_dtype(betas, model.j_template)
    jd = model.j_shapedirs[..., :s].astype(dtype)
    return model.j_template.astype(dtype) + jnp.einsum("...s,jcs->...jc", betas.astype(dtype), jd)


# Internally the batch dim n is the last (minor) axis, so every step of the
# chain and of the skinning is an elementwise expression over contiguous
# vectors that XLA fuses into a few vectorised loops: rotations are
# [3, 3, J, n], joint positions [3, J, n], vertices [n, 3, V] (planar).


def mat3(a: jax.Array, b: jax.Array) -> jax.Array:
    """[3, 3, n] @ [3, 3, n] written out (no reduce op)."""
    return a[:, 0, None] * b[None, 0] + a[:, 1, None] * b[None, 1] + a[:, 2, None] * b[None, 2]


def mat3_vec(a: jax.Array, v: jax.Array) -> jax.Array:
    """[3, 3, ...] @ [3, ...] written out."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


def chain_levels(parents: tuple[int, ...]) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """The joints below the root grouped by their depth in the tree: one `(joints, parents)`
    pair of index tuples per level, in order (SMPL: 8 levels below the root for its 23 other
    joints; the tree has depth 9)."""
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    levels = []
    for d in range(1, max(depth, default=0) + 1):
        js = tuple(j for j in range(len(parents)) if depth[j] == d)
        levels.append((js, tuple(parents[j] for j in js)))
    return tuple(levels)


def _take(x: jax.Array, idx, axis: int) -> jax.Array:
    """`jnp.take(x, idx, axis)` for static indices, as slices of the runs of consecutive
    indices, concatenated (no gather op, which XLA's CPU backend does not fuse)."""
    idx = [int(i) for i in idx]
    if idx == list(range(x.shape[axis])):
        return x
    parts, start = [], 0
    for k in range(1, len(idx) + 1):
        if k == len(idx) or idx[k] != idx[k - 1] + 1:
            parts.append(jax.lax.slice_in_dim(x, idx[start], idx[k - 1] + 1, axis=axis))
            start = k
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=axis)


def _chain_plan(parents: tuple[int, ...]):
    """Per level `(joints, parents, each parent's position in the level above)`, and where each
    joint lands in the levels' concatenated order."""
    levels = chain_levels(tuple(parents))
    order = (0,) + tuple(j for js, _ in levels for j in js)
    inv = tuple(order.index(j) for j in range(len(parents)))
    plan, prev = [], (0,)
    for js, ps in levels:
        where = {j: i for i, j in enumerate(prev)}
        plan.append((js, ps, tuple(where[p] for p in ps)))
        prev = js
    return tuple(plan), inv


def _chain_levels_fwd(parents, rot, j_rest):
    """The level-by-level chain (what `kinematic_chain` computes)."""
    plan, inv = _chain_plan(parents)
    rots, poss = [rot[:, :, :1]], [j_rest[:, :1]]
    for js, ps, local in plan:
        gp = _take(rots[-1], local, axis=2)  # [3, 3, m, n] the parents' global rotations
        r = _take(rot, js, axis=2)
        bone = _take(j_rest, js, axis=1) - _take(j_rest, ps, axis=1)  # [3, m, n]
        rots.append(mat3(gp, r))
        poss.append(_take(poss[-1], local, axis=1) + mat3_vec(gp, bone))
    g_rot, g_pos = jnp.concatenate(rots, axis=2), jnp.concatenate(poss, axis=1)
    return _take(g_rot, inv, axis=2), _take(g_pos, inv, axis=1)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def kinematic_chain(parents: tuple[int, ...], rot: jax.Array, j_rest: jax.Array):
    """rot [3, 3, J, n] local rotations, j_rest [3, J, n] rest joints ->
    global rotations [3, 3, J, n] and posed joints [3, J, n].

    Level by level (`chain_levels`): every joint of a level takes its parent's transform from
    the level above in one batched step, so the graph holds one step per level of the tree
    below the root (8 for SMPL) instead of one per joint (23), and no op reads or writes the whole chain per
    joint (as the steps of a `lax.scan` over the joints, `scan_chain`, do): 5-7x faster than
    the scan on 2 CPU cores. Differentiated, it is the scan (a custom VJP whose forward rule
    runs `scan_chain` under `jax.vjp`): its gradient compiles as fast as the scan's, in a
    fraction of the time of the levels' autodiff. Being a custom VJP, it supports reverse mode
    (grad, vjp, jacrev), not jvp.

    `joints` (the joints-only path of data generation) uses it. `forward` and
    `joints_and_keypoints` keep `scan_chain`: there the chain is a small part of the run time,
    and the scan's shorter compile is what counts (the levels compile in about twice its time,
    `bench_compile.py`)."""
    assert all(parents[j] < j for j in range(1, len(parents))), "parents must precede their children"
    return _chain_levels_fwd(parents, rot, j_rest)


def _chain_fwd(parents, rot, j_rest):
    # Differentiated, the chain is the scan's, forward and backward: its compile is a small
    # fraction of the level-by-level chain's autodiff (or of a hand-written level-by-level
    # backward pass), and it runs as fast. The scan's primal outputs are the results (equal to
    # the levels' to float rounding), its VJP, a pytree of residuals, the residual.
    return jax.vjp(lambda r, j: scan_chain(parents, r, j), rot, j_rest)


def _chain_bwd(parents, vjp, g):
    return vjp(g)


kinematic_chain.defvjp(_chain_fwd, _chain_bwd)


def scan_chain(parents: tuple[int, ...], rot: jax.Array, j_rest: jax.Array):
    """The chain as a `lax.scan` over the joints, the parent's transform read from the carry by
    index (the form before `kinematic_chain`; same arguments and results). Kept as a
    reference for tests and benchmarks."""
    J = len(parents)
    par = np.asarray(parents[1:], np.int32)
    n = rot.shape[-1]
    rel = jnp.moveaxis(j_rest[:, 1:] - j_rest[:, par], 1, 0)  # [J-1, 3, n] bone vectors
    g_rot = jnp.zeros((J, 3, 3, n), rot.dtype).at[0].set(rot[:, :, 0])
    g_pos = jnp.zeros((J, 3, n), rot.dtype).at[0].set(j_rest[:, 0])

    def step(carry, x):
        g_rot, g_pos = carry
        j, p, r, d = x
        gp = g_rot[p]
        return (g_rot.at[j].set(mat3(gp, r)), g_pos.at[j].set(g_pos[p] + mat3_vec(gp, d))), None

    xs = (jnp.arange(1, J, dtype=jnp.int32), jnp.asarray(par), jnp.moveaxis(rot[:, :, 1:], 2, 0), rel)
    (g_rot, g_pos), _ = jax.lax.scan(step, (g_rot, g_pos), xs)
    return jnp.moveaxis(g_rot, 0, 2), jnp.moveaxis(g_pos, 0, 1)


def _local_rotations(pose: jax.Array, num_joints: int, n: int, batch: tuple[int, ...], dtype) -> jax.Array:
    """Validated pose of any accepted form -> [3, 3, J, n]."""
    J = num_joints
    kind = _pose_kind(pose, J)
    if kind == "matrix":
        m = jnp.broadcast_to(pose.astype(dtype), batch + (J, 3, 3)).reshape(n, J, 3, 3)
        return jnp.transpose(m, (2, 3, 1, 0))
    aa = jnp.broadcast_to(pose.astype(dtype).reshape(pose.shape[:-1] + (J, 3)) if kind == "flat"
                          else pose.astype(dtype), batch + (J, 3)).reshape(n, J, 3)
    aa = jnp.transpose(aa, (2, 1, 0))  # [3, J, n]
    r = rodrigues(aa[0], aa[1], aa[2])
    return jnp.stack(r, axis=0).reshape(3, 3, J, n)


def _pose_kind(pose: jax.Array, J: int) -> str:
    shape = tuple(pose.shape)
    if pose.ndim >= 3 and shape[-3:] == (J, 3, 3):
        return "matrix"
    if pose.ndim >= 2 and shape[-2:] == (J, 3):
        return "axis_angle"
    if pose.ndim >= 1 and shape[-1] == 3 * J:
        return "flat"
    raise ValueError(
        f"pose: expected axis-angle [..., {J}, 3] or [..., {3 * J}], or rotation matrices "
        f"[..., {J}, 3, 3]; got shape {shape}")


def _prepare(model: BodyModel, betas, pose, transl):
    """Validates the inputs; returns betas [n, S'], rot [3, 3, J, n], transl [n, 3] | None, batch, dtype."""
    betas = _check_betas(model, betas)
    pose = jnp.asarray(pose)
    J = model.num_joints
    kind = _pose_kind(pose, J)
    pose_batch = {"matrix": pose.shape[:-3], "axis_angle": pose.shape[:-2], "flat": pose.shape[:-1]}[kind]
    transl = _check_transl(transl)
    shapes = [betas.shape[:-1], pose_batch] + ([] if transl is None else [transl.shape[:-1]])
    try:
        batch = tuple(np.broadcast_shapes(*shapes))
    except ValueError:
        raise ValueError(
            f"leading dims do not broadcast: betas {tuple(betas.shape)}, pose {tuple(pose.shape)}, "
            f"transl {None if transl is None else tuple(transl.shape)}") from None
    dtype = _float_dtype(betas, pose, model.v_template, *(() if transl is None else (transl,)))
    n = int(np.prod(batch, dtype=np.int64))
    betas = jnp.broadcast_to(betas.astype(dtype), batch + betas.shape[-1:]).reshape(n, -1)
    rot = _local_rotations(pose, J, n, batch, dtype)
    if transl is not None:
        transl = jnp.broadcast_to(transl.astype(dtype), batch + (3,)).reshape(n, 3)
    return betas, rot, transl, batch, dtype


# Linear blend skinning. a [J, 12, n]: per joint and example, the skinning
# transform (rotation row-major, then translation); w [J, V]; vp [n, 3, V].
# out[n, v, c] = sum_j w[j, v] (sum_d R[j, c, d] vp[n, d, v] + t[j, c]).
#
# The forward is written out per joint so that it fuses into one pass over the
# vertices (no [n, V, 12] blended-transform array). Autodiff of that form
# would become hundreds of separate reductions over V, so the VJP is written
# by hand: one fused pass for the vertex cotangent and two dense contractions
# over V for the transforms' and the weights' (XLA drops what is not used).
# Being a custom VJP, it supports reverse mode (grad, vjp, jacrev), not jvp.


def _skin_primal(a: jax.Array, w: jax.Array, vp: jax.Array) -> jax.Array:
    x, y, z = vp[:, 0], vp[:, 1], vp[:, 2]
    acc = [None, None, None]
    for j in range(w.shape[0]):
        for c in range(3):
            term = w[j] * (a[j, 3 * c][:, None] * x + a[j, 3 * c + 1][:, None] * y
                           + a[j, 3 * c + 2][:, None] * z + a[j, 9 + c][:, None])
            acc[c] = term if acc[c] is None else acc[c] + term
    return jnp.stack(acc, axis=-1)


@jax.custom_vjp
def _skin(a: jax.Array, w: jax.Array, vp: jax.Array) -> jax.Array:
    return _skin_primal(a, w, vp)


def _skin_fwd(a, w, vp):
    return _skin_primal(a, w, vp), (a, w, vp)


def _skin_bwd(res, g):
    a, w, vp = res
    J, _, n = a.shape
    V = w.shape[1]
    gp = materialise(jnp.transpose(g, (0, 2, 1)))  # [n, 3, V]
    # vertex cotangent: the blended rotation, transposed, applied to g.
    acc = [None, None, None]
    for j in range(J):
        for d in range(3):
            term = w[j] * (a[j, d][:, None] * gp[:, 0] + a[j, 3 + d][:, None] * gp[:, 1]
                           + a[j, 6 + d][:, None] * gp[:, 2])
            acc[d] = term if acc[d] is None else acc[d] + term
    d_vp = jnp.stack(acc, axis=1)
    # outer products g_c * (vp_d, 1), as one broadcast product [n, 3, 4, V] (written in one
    # pass: a stack of the twelve slices ran as twelve passes and a copy), then contractions
    # over V, [n 12, V] x [J, V] -> [n 12, J] (the product's faster orientation here).
    vp1 = jnp.pad(vp, ((0, 0), (0, 1), (0, 0)), constant_values=1)  # [n, 4, V]
    x = (gp[:, :, None, :] * vp1[:, None, :, :]).reshape(n * 12, V)
    d_a = jax.lax.dot_general(x, w, (((1,), (1,)), ((), ()))).reshape(n, 3, 4, J)
    # back to a's order: the rotation row-major (c, d), then the translation (c)
    d_a = jnp.concatenate([d_a[:, :, :3].reshape(n, 9, J), d_a[:, :, 3]], axis=1).transpose(2, 1, 0)
    a4 = jnp.concatenate([a[:, :9].reshape(J, 3, 3, n), a[:, 9:].reshape(J, 3, 1, n)], axis=2)
    d_w = jnp.transpose(a4, (0, 3, 1, 2)).reshape(J, n * 12) @ x
    return d_a, d_w, d_vp


_skin.defvjp(_skin_fwd, _skin_bwd)


def _rest_joints_t(model: BodyModel, betas: jax.Array) -> jax.Array:
    """betas [n, S'] -> rest joints [3, J, n]."""
    s = betas.shape[-1]
    jd = model.j_shapedirs[..., :s].astype(betas.dtype)
    return (jnp.transpose(model.j_template.astype(betas.dtype))[..., None]
            + jnp.einsum("ns,jcs->cjn", betas, jd))


@jax.jit
def joints(model: BodyModel, betas: ArrayLike, pose: ArrayLike, transl: ArrayLike | None = None) -> jax.Array:
    """Posed joints `[..., J, 3]` only: rest joints from the cached regressed
    template and shape directions, then the kinematic chain. Equal to
    `forward(...).joints`, at a small fraction of the cost. Arguments as in
    `forward`."""
    betas, rot, transl, batch, dtype = _prepare(model, betas, pose, transl)
    _, pos = kinematic_chain(model.parents, rot, _rest_joints_t(model, betas))
    pos = jnp.transpose(pos, (2, 1, 0))  # [n, J, 3]
    if transl is not None:
        pos = pos + transl[:, None, :]
    return pos.reshape(batch + (model.num_joints, 3))


@jax.jit
def forward(model: BodyModel, betas: ArrayLike, pose: ArrayLike, transl: ArrayLike | None = None) -> Output:
    """The SMPL function.

    Args:
      model: a `BodyModel`.
      betas: `[..., S']` shape coefficients, S' <= S (missing ones are zero).
      pose: axis-angle `[..., J, 3]` or `[..., J*3]`, or rotation matrices
        `[..., J, 3, 3]`; joint 0 is the global orientation.
      transl: optional `[..., 3]` global translation.

    Returns:
      `Output(vertices [..., V, 3], joints [..., J, 3], transforms [..., J, 4, 4])`.

    Raises:
      ValueError: at trace time, for shapes that do not fit the model.
    """
    betas, rot, transl, batch, dtype = _prepare(model, betas, pose, transl)
    V, J = model.num_vertices, model.num_joints
    n, s = betas.shape

    # 1.-4. shape and pose blend shapes, one matmul straight into the planar
    # [n, 3, V] layout: [betas, (R_j - I) for joints 1.., row-major] @ dirs.
    dirs = [jnp.transpose(model.shapedirs[..., :s].astype(dtype), (2, 1, 0)).reshape(s, 3 * V)]
    coeffs = [betas]
    if model.posedirs is not None:
        eye = jnp.eye(3, dtype=dtype)[:, :, None, None]
        coeffs.append(jnp.transpose(rot[:, :, 1:] - eye, (3, 2, 0, 1)).reshape(n, 9 * (J - 1)))
        dirs.append(model.posedirs.astype(dtype).reshape(9 * (J - 1), 3 * V))
    v_posed = (jnp.transpose(model.v_template.astype(dtype)).reshape(1, 3 * V)
               + jnp.concatenate(coeffs, axis=1) @ jnp.concatenate(dirs, axis=0))
    # rest joints regressed from the shaped template (linear in betas)
    jreg = model.j_regressor.astype(dtype)
    j_tmpl = jreg @ model.v_template.astype(dtype)  # [J, 3]
    j_dirs = jnp.einsum("jv,vcs->cjs", jreg, model.shapedirs[..., :s].astype(dtype))  # [3, J, S']
    j_rest = jnp.transpose(j_tmpl)[..., None] + jnp.einsum("cjs,ns->cjn", j_dirs, betas)
    # 5. kinematic chain; skinning transforms map rest-space points.
    g_rot, g_pos = scan_chain(model.parents, rot, j_rest)  # compiles fastest (kinematic_chain: `joints`)
    t_skin = g_pos - mat3_vec(g_rot, j_rest)  # [3, J, n]
    a = jnp.concatenate([g_rot.reshape(9, J, n), t_skin], axis=0).transpose(1, 0, 2)  # [J, 12, n]
    # Materialise the skinning loop's inputs, so that XLA does not fold their
    # producers (a strided matmul output, the chain) into it.
    v_posed, a = materialise(v_posed.reshape(n, 3, V)), materialise(a)
    # 6. linear blend skinning, weights [J, V], written out contiguously: as a product with the
    # identity (exact), since `materialise` of a constant (a model closed over by a jit) took
    # XLA's constant folding a second, the product 0.2 s.
    w = jnp.eye(J, dtype=dtype) @ jnp.transpose(model.lbs_weights.astype(dtype))
    verts = _skin(a, w, v_posed)  # [n, V, 3]

    g_pos = jnp.transpose(g_pos, (2, 1, 0))  # [n, J, 3]
    if transl is not None:
        verts = verts + transl[:, None, :]
        g_pos = g_pos + transl[:, None, :]
    g_rot = jnp.transpose(g_rot, (3, 2, 0, 1))  # [n, J, 3, 3]
    top = jnp.concatenate([g_rot, g_pos[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], dtype), (n, J, 1, 4))
    transforms = jnp.concatenate([top, bottom], axis=-2)
    return Output(
        vertices=verts.reshape(batch + (V, 3)),
        joints=g_pos.reshape(batch + (J, 3)),
        transforms=transforms.reshape(batch + (J, 4, 4)),
    )


def keypoints(model: BodyModel, output: Output) -> jax.Array:
    """The model's keypoints (the 14 SLP keypoints, LSP order) from a forward
    pass: `[..., K, 3]`, each a fixed weighted sum of posed joints and
    vertices (`model.keypoints`; names in `keypoint_names(model)`)."""
    if not model.keypoints:
        raise ValueError("this model has no keypoint regressor (BodyModel.keypoints is empty)")
    rows = []
    for _, jw, vw in model.keypoints:
        terms = ([output.joints[..., j, :] * w for j, w in jw]
                 + [output.vertices[..., v, :] * w for v, w in vw])
        rows.append(sum(terms[1:], terms[0]))
    return jnp.stack(rows, axis=-2)


def keypoint_names(model: BodyModel) -> tuple[str, ...]:
    return tuple(name for name, _, _ in model.keypoints)


@jax.jit
def joints_and_keypoints(model: BodyModel, betas: ArrayLike, pose: ArrayLike,
                         transl: ArrayLike | None = None) -> tuple[jax.Array, jax.Array]:
    """Posed joints `[..., J, 3]` and keypoints `[..., K, 3]` without skinning the mesh:
    the joints as in `joints`, and only the few vertices the keypoint regressor
    uses (`model.keypoints`) are shaped, pose-blended and skinned. Equal to
    `forward` + `keypoints`. Arguments as in `forward`."""
    if not model.keypoints:
        raise ValueError("this model has no keypoint regressor (BodyModel.keypoints is empty)")
    betas, rot, transl, batch, dtype = _prepare(model, betas, pose, transl)
    J, n, s = model.num_joints, betas.shape[0], betas.shape[1]
    j_rest = _rest_joints_t(model, betas)
    g_rot, g_pos = scan_chain(model.parents, rot, j_rest)  # [3, 3, J, n], [3, J, n]; compiles fastest
    t_skin = g_pos - mat3_vec(g_rot, j_rest)
    vids = np.array(sorted({v for _, _, vw in model.keypoints for v, _ in vw}), np.int64)
    if len(vids):
        vt = model.v_template[vids].astype(dtype)  # [Q, 3]
        v = vt[None] + jnp.einsum("ns,qcs->nqc", betas, model.shapedirs[vids][..., :s].astype(dtype))
        if model.posedirs is not None:
            feat = jnp.transpose(rot[:, :, 1:] - jnp.eye(3, dtype=dtype)[:, :, None, None],
                                 (3, 2, 0, 1)).reshape(n, 9 * (J - 1))
            v = v + jnp.einsum("np,pcq->nqc", feat, model.posedirs[:, :, vids].astype(dtype))
        w = model.lbs_weights[vids].astype(dtype)  # [Q, J]
        r = jnp.einsum("qj,cdjn->nqcd", w, g_rot)
        t = jnp.einsum("qj,cjn->nqc", w, t_skin)
        verts = jnp.einsum("nqcd,nqd->nqc", r, v) + t  # [n, Q, 3]
    pos = jnp.transpose(g_pos, (2, 1, 0))  # [n, J, 3]
    if transl is not None:
        pos = pos + transl[:, None, :]
        if len(vids):
            verts = verts + transl[:, None, :]
    where = {int(v): i for i, v in enumerate(vids)}
    rows = []
    for _, jw, vw in model.keypoints:
        terms = [pos[:, j] * w for j, w in jw] + [verts[:, where[v]] * w for v, w in vw]
        rows.append(sum(terms[1:], terms[0]))
    kp = jnp.stack(rows, axis=1)
    return pos.reshape(batch + (J, 3)), kp.reshape(batch + (len(rows), 3))
