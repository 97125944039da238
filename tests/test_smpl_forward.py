"""smpl.forward / smpl.joints against an independent NumPy SMPL, and under jit/vmap/grad."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smpl
from numpy_smpl import rodrigues, smpl_forward

fwd = jax.jit(smpl.forward)
B = 3  # one batch size for the whole module: XLA compiles each shape once


def _inputs(rng, b=B, scale=0.6):
    return (rng.normal(size=(b, 10)).astype(np.float32),
            (scale * rng.normal(size=(b, 24, 3))).astype(np.float32),
            rng.normal(size=(b, 3)).astype(np.float32))


def test_matches_numpy_reference(small_model, small_arrays, rng):
    betas, pose, transl = _inputs(rng, scale=0.8)
    out = fwd(small_model, betas, pose, transl)
    for i in range(B):
        v_ref, j_ref = smpl_forward(small_arrays, betas[i], pose[i], transl[i])
        np.testing.assert_allclose(np.asarray(out.vertices[i]), v_ref, atol=1e-5)
        np.testing.assert_allclose(np.asarray(out.joints[i]), j_ref, atol=1e-5)


def test_fewer_betas_means_zero_rest(small_model, small_arrays, rng):
    betas, pose, _ = _inputs(rng)
    out = fwd(small_model, betas[:, :4], pose)
    padded = np.concatenate([betas[:, :4], np.zeros((B, 6), np.float32)], 1)
    ref = fwd(small_model, padded, pose)
    np.testing.assert_allclose(np.asarray(out.vertices), np.asarray(ref.vertices), atol=1e-6)
    v_ref, _ = smpl_forward(small_arrays, betas[0, :4], pose[0])
    np.testing.assert_allclose(np.asarray(out.vertices[0]), v_ref, atol=1e-5)


def test_zero_pose_zero_betas_gives_template(small_model, small_arrays):
    out = smpl.forward(small_model, np.zeros(10), np.zeros((24, 3)))
    np.testing.assert_allclose(np.asarray(out.vertices), small_arrays["v_template"], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.joints), small_arrays["J_regressor"] @ small_arrays["v_template"],
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(smpl.rest_joints(small_model, np.zeros(10))),
                               small_arrays["J_regressor"] @ small_arrays["v_template"], atol=1e-6)


def test_root_rotation_is_rigid(small_model, rng):
    betas, pose, _ = _inputs(rng)
    base = smpl.forward(small_model, betas[0], pose[0])
    r = np.array([0.3, -1.1, 0.7])
    pose2 = pose[0].copy()
    # compose the extra global rotation with the root's own
    R = rodrigues(r) @ rodrigues(pose2[0])
    pose_m = np.asarray(smpl.pose_to_matrices(pose2, 24)).copy()
    pose_m[0] = R
    rot = smpl.forward(small_model, betas[0], pose_m)
    root = np.asarray(base.joints[0])
    expect = (np.asarray(base.vertices) - root) @ rodrigues(r).T + root
    np.testing.assert_allclose(np.asarray(rot.vertices), expect, atol=1e-5)


def test_pose_formats_and_broadcasting(small_model, rng):
    betas, pose, transl = _inputs(rng)
    ref = fwd(small_model, betas, pose, transl)
    flat = fwd(small_model, betas, pose.reshape(B, 72), transl)
    mats = fwd(small_model, betas, smpl.pose_to_matrices(pose, 24), transl)
    for o in (flat, mats):
        np.testing.assert_allclose(np.asarray(o.vertices), np.asarray(ref.vertices), atol=1e-5)
    # unbatched
    one = smpl.forward(small_model, betas[1], pose[1], transl[1])
    assert one.vertices.shape == (300, 3) and one.transforms.shape == (24, 4, 4)
    np.testing.assert_allclose(np.asarray(one.vertices), np.asarray(ref.vertices[1]), atol=1e-5)
    # leading dims [2, 3] and betas broadcast against pose
    p23 = np.stack([pose, pose[::-1]])
    o23 = smpl.forward(small_model, betas[0], p23)
    assert o23.vertices.shape == (2, 3, 300, 3)
    np.testing.assert_allclose(np.asarray(o23.vertices[1, 2]),
                               np.asarray(smpl.forward(small_model, betas[0], pose[0]).vertices), atol=1e-5)


def test_transforms(small_model, rng):
    betas, pose, transl = _inputs(rng)
    out = fwd(small_model, betas, pose, transl)
    T = np.asarray(out.transforms)
    np.testing.assert_allclose(T[..., :3, 3], np.asarray(out.joints), atol=1e-6)
    R = T[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(T[..., 3, :], np.broadcast_to([0, 0, 0, 1], T[..., 3, :].shape))


def test_joints_fast_path_equals_forward(small_model, rng):
    betas, pose, transl = _inputs(rng, scale=1.0)
    j_fast = jax.jit(smpl.joints)(small_model, betas, pose, transl)
    np.testing.assert_allclose(np.asarray(j_fast), np.asarray(fwd(small_model, betas, pose, transl).joints),
                               atol=1e-6)


def test_model_without_posedirs(small_arrays, rng):
    a = dict(small_arrays)
    a.pop("posedirs")
    m = smpl.BodyModel.create(a["v_template"], a["shapedirs"], a["J_regressor"], a["weights"], a["f"],
                              a["kintree_table"][0])
    assert m.posedirs is None
    betas, pose, _ = _inputs(rng)
    out = smpl.forward(m, betas, pose)
    v_ref, _ = smpl_forward(a, betas[1], pose[1])
    np.testing.assert_allclose(np.asarray(out.vertices[1]), v_ref, atol=1e-5)


def test_jit_vmap_match_eager(small_model, rng):
    betas, pose, transl = _inputs(rng)
    eager = smpl.forward(small_model, betas, pose, transl)
    vm = jax.vmap(smpl.forward, in_axes=(None, 0, 0, 0))(small_model, betas, pose, transl)
    jt = fwd(small_model, betas, pose, transl)
    for o in (vm, jt):
        np.testing.assert_allclose(np.asarray(o.vertices), np.asarray(eager.vertices), atol=1e-6)
        np.testing.assert_allclose(np.asarray(o.transforms), np.asarray(eager.transforms), atol=1e-6)


def _loss(model, betas, pose, transl):
    out = smpl.forward(model, betas, pose, transl)
    return jnp.sum(jnp.sin(3 * out.vertices)) + jnp.sum(out.joints ** 2)


_grad = jax.jit(jax.grad(_loss, argnums=(0, 1, 2, 3)))


@pytest.fixture(scope="module")
def grads(small_model):
    inputs = _inputs(np.random.default_rng(5))
    return inputs, _grad(small_model, *inputs)


def test_grad_matches_reference_autodiff(small_model, grads):
    """The hand-written skinning VJP against JAX autodiff of a plain dense LBS."""
    (betas, pose, transl), (_, *g) = grads

    def dense_lbs(betas, pose, transl):
        m = small_model
        rot = jax.vmap(smpl.rotations.axis_angle_to_matrix)(pose)
        v = m.v_template + jnp.einsum("bs,vcs->bvc", betas, m.shapedirs)
        j = jnp.einsum("jv,bvc->bjc", m.j_regressor, v)
        feat = (rot[:, 1:] - jnp.eye(3)).reshape(len(betas), -1)
        v = v + jnp.einsum("bp,pcv->bvc", feat, m.posedirs)
        G = [None] * 24
        for k in range(24):
            p = m.parents[k]
            t = j[:, k] if p < 0 else j[:, k] - j[:, p]
            loc = jnp.concatenate([jnp.concatenate([rot[:, k], t[:, :, None]], 2),
                                   jnp.broadcast_to(jnp.array([[0., 0, 0, 1]]), (len(betas), 1, 4))], 1)
            G[k] = loc if p < 0 else G[p] @ loc
        G = jnp.stack(G, 1)
        tr = G[..., :3, 3] - jnp.einsum("bjcd,bjd->bjc", G[..., :3, :3], j)
        A = jnp.concatenate([G[..., :3, :3].reshape(len(betas), 24, 9), tr], -1)
        T = jnp.einsum("vj,bjk->bvk", m.lbs_weights, A)
        verts = jnp.einsum("bvcd,bvd->bvc", T[..., :9].reshape(len(betas), -1, 3, 3), v) + T[..., 9:]
        verts = verts + transl[:, None]
        joints = G[..., :3, 3] + transl[:, None]
        return jnp.sum(jnp.sin(3 * verts)) + jnp.sum(joints ** 2)

    g_ref = jax.jit(jax.grad(dense_lbs, argnums=(0, 1, 2)))(betas, pose, transl)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-4)


def test_grad_with_respect_to_the_model(small_model, grads, rng):
    """Gradients also flow into the model's arrays (e.g. to fit a template)."""
    (betas, pose, transl), (g, *_) = grads
    eps = 1e-3
    # directional derivative along a random perturbation of every model array
    d = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape), x.dtype), small_model)
    shift = lambda s: jax.tree_util.tree_map(lambda x, y: x + s * y, small_model, d)  # noqa: E731
    loss = jax.jit(_loss)
    fd = (loss(shift(eps), betas, pose, transl) - loss(shift(-eps), betas, pose, transl)) / (2 * eps)
    dd = sum(jnp.sum(a * b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(d)))
    np.testing.assert_allclose(float(dd), float(fd), rtol=2e-2)
    # in particular the skinning weights and the template (through the joint regressor) get gradients
    assert np.any(np.asarray(g.lbs_weights) != 0) and np.any(np.asarray(g.j_regressor) != 0)


def test_grad_finite_at_zero_pose(small_model):
    g = _grad(small_model, jnp.zeros((B, 10)), jnp.zeros((B, 24, 3)), jnp.zeros((B, 3)))[1:3]
    for x in g:
        assert np.all(np.isfinite(np.asarray(x)))
    assert np.any(np.asarray(g[1]) != 0)


def test_float64_when_x64_enabled_and_finite_differences():
    code = textwrap.dedent("""
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np
        from jax.test_util import check_grads
        import smpl
        from smpl.testing import random_model
        m = random_model(seed=1, num_vertices=120)
        assert m.v_template.dtype == jnp.float64, m.v_template.dtype
        rng = np.random.default_rng(0)
        b = rng.normal(size=(2, 10)); p = 0.5 * rng.normal(size=(2, 24, 3)); t = rng.normal(size=(2, 3))
        out = smpl.forward(m, b, p, t)
        assert out.vertices.dtype == jnp.float64
        f = lambda b, p, t: jnp.sum(jnp.sin(3 * smpl.forward(m, b, p, t).vertices))
        check_grads(f, (b, p, t), order=1, modes=["rev"], eps=1e-6, atol=1e-6, rtol=1e-6)
        check_grads(f, (b, np.zeros((2, 24, 3)), t), order=1, modes=["rev"], eps=1e-6, atol=1e-6, rtol=1e-6)
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


@pytest.mark.parametrize("pose_shape,match", [((24, 2), "pose"), ((23, 3), "pose"), ((70,), "pose")])
def test_bad_pose_shape(small_model, pose_shape, match):
    with pytest.raises(ValueError, match=match):
        smpl.forward(small_model, np.zeros(10), np.zeros(pose_shape))


def test_bad_betas_transl_and_broadcast(small_model):
    with pytest.raises(ValueError, match="betas"):
        smpl.forward(small_model, np.zeros(11), np.zeros((24, 3)))
    with pytest.raises(ValueError, match="transl"):
        smpl.forward(small_model, np.zeros(10), np.zeros((24, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="broadcast"):
        smpl.forward(small_model, np.zeros((3, 10)), np.zeros((4, 24, 3)))
    with pytest.raises(ValueError, match="betas"):
        smpl.joints(small_model, np.zeros(12), np.zeros((24, 3)))


# --- the kinematic chain (level by level), against a per-joint numpy loop -----------------

def _numpy_chain(parents, rot, j_rest):
    """rot [3, 3, J, n], j_rest [3, J, n] -> global rotations and positions, joint by joint."""
    rot, j_rest = np.asarray(rot, np.float64), np.asarray(j_rest, np.float64)
    J, n = rot.shape[2], rot.shape[3]
    g_rot, g_pos = np.zeros((3, 3, J, n)), np.zeros((3, J, n))
    for i in range(n):
        for j in range(J):
            p = parents[j]
            if p < 0:
                g_rot[:, :, j, i], g_pos[:, j, i] = rot[:, :, j, i], j_rest[:, j, i]
            else:
                g_rot[:, :, j, i] = g_rot[:, :, p, i] @ rot[:, :, j, i]
                g_pos[:, j, i] = g_pos[:, p, i] + g_rot[:, :, p, i] @ (j_rest[:, j, i] - j_rest[:, p, i])
    return g_rot, g_pos


def _unrolled_chain(parents, rot, j_rest):
    """The straightforward jax chain (one step per joint), for the gradient's reference."""
    g_rot, g_pos = [rot[:, :, 0]], [j_rest[:, 0]]
    for j in range(1, len(parents)):
        p = parents[j]
        g_rot.append(jnp.einsum("abn,bcn->acn", g_rot[p], rot[:, :, j]))
        g_pos.append(g_pos[p] + jnp.einsum("abn,bn->an", g_rot[p], j_rest[:, j] - j_rest[:, p]))
    return jnp.stack(g_rot, axis=2), jnp.stack(g_pos, axis=1)


# SMPL's tree (already in level order) and one whose levels interleave in the index order.
CHAIN_TREES = [smpl.model.SMPL_PARENTS, (-1, 0, 1, 0, 3, 2, 2, 5, 0)]


@pytest.mark.parametrize("parents", CHAIN_TREES)
def test_kinematic_chain_levels(parents, rng):
    from smpl import lbs
    J, n = len(parents), 3
    rot = rng.normal(size=(3, 3, J, n)).astype(np.float32)
    j_rest = rng.normal(size=(3, J, n)).astype(np.float32)
    levels = lbs.chain_levels(parents)
    assert sorted(j for js, _ in levels for j in js) == list(range(1, J))
    if parents == smpl.model.SMPL_PARENTS:
        assert len(levels) == 8  # depth 9 with the root
    ref = _numpy_chain(parents, rot, j_rest)
    for chain in (lbs.kinematic_chain, lbs.scan_chain):
        out = jax.jit(chain, static_argnums=0)(parents, jnp.asarray(rot), jnp.asarray(j_rest))
        for a, b in zip(out, ref):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-5)
    # the custom VJP against autodiff of the unrolled chain
    w = [rng.normal(size=x.shape).astype(np.float32) for x in ref]

    def loss(chain):
        return lambda r, j: sum(jnp.sum(x * wi) for x, wi in zip(chain(parents, r, j), w))

    val, got = jax.value_and_grad(loss(lbs.kinematic_chain), (0, 1))(jnp.asarray(rot), jnp.asarray(j_rest))
    want_val, want = jax.value_and_grad(loss(_unrolled_chain), (0, 1))(jnp.asarray(rot), jnp.asarray(j_rest))
    np.testing.assert_allclose(float(val), float(want_val), rtol=1e-5)  # the primal, differentiated
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_materialise_is_exact_and_passes_its_cotangent_through():
    from smpl.ops import materialise

    special = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-45, -3.4e38, 1.5], np.float32)
    x = np.concatenate([special, np.random.default_rng(0).normal(size=56).astype(np.float32)]).reshape(8, 8)
    for dt in (np.float32, np.float16):
        with np.errstate(over="ignore"):  # -3.4e38 becomes -inf in float16
            xd = x.astype(dt)
        y = np.asarray(jax.jit(materialise)(xd))
        assert y.dtype == dt
        # the same bits: a NaN stays that NaN, -0.0 stays negative
        np.testing.assert_array_equal(y.view(np.uint8), xd.view(np.uint8))
    g = np.random.default_rng(1).normal(size=(8, 8)).astype(np.float32)
    _, vjp = jax.vjp(materialise, np.nan_to_num(x))
    np.testing.assert_array_equal(np.asarray(vjp(g)[0]), g)
