"""Metrics against numpy references written here and hand-made cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from patient_jax import metrics as PM


def np_procrustes(x, y):
    """Umeyama similarity alignment of x onto y (numpy, per example)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, s, vt = np.linalg.svd(yc.T @ xc)
    d = np.sign(np.linalg.det(u @ vt))
    D = np.diag([1, 1, d])
    r = u @ D @ vt
    scale = np.trace(np.diag(s) @ D) / (xc ** 2).sum()
    return scale * xc @ r.T + my


def test_mpjpe_2d_and_pck_against_numpy(rng):
    p, t = rng.normal(size=(5, 3, 14, 2)) * 10, rng.normal(size=(5, 3, 14, 2)) * 10
    v = (rng.uniform(size=(5, 3, 14)) > 0.3).astype(np.float32)
    e = np.linalg.norm(p - t, axis=-1)
    np.testing.assert_allclose(PM.mpjpe_2d(p, t), e.mean(-1), rtol=1e-5)
    np.testing.assert_allclose(PM.mpjpe_2d(p, t, v), (e * v).sum(-1) / v.sum(-1), rtol=1e-5)
    torso = np.linalg.norm(t[..., 8, :] - t[..., 3, :], axis=-1)[..., None]
    np.testing.assert_array_equal(np.asarray(PM.pck(p, t)), (e < 0.3 * torso).astype(np.float32))
    head = np.linalg.norm(t[..., 13, :] - t[..., 12, :], axis=-1)[..., None]
    np.testing.assert_array_equal(np.asarray(PM.pckh(p, t)), (e < 0.5 * head).astype(np.float32))
    assert np.all(np.isnan(np.asarray(PM.pck(p, t, v))[v == 0]))


def test_pck_at_the_threshold_boundary():
    t = np.zeros((14, 2))
    t[8], t[3] = [0, 0], [10, 0]  # torso 10 px: threshold 3 px
    p = t.copy()
    p[0] = t[0] + [2.999, 0]
    p[1] = t[1] + [3.001, 0]
    p[2] = t[2] + [0, 3.0]  # exactly at the threshold: not below it
    r = np.asarray(PM.pck(p, t))
    assert r[0] == 1.0 and r[1] == 0.0 and r[2] == 0.0


def test_mpjpe_3d_roots(rng):
    p, t = rng.normal(size=(4, 14, 3)), rng.normal(size=(4, 14, 3))
    rp, rt = (p[:, 2] + p[:, 3]) / 2, (t[:, 2] + t[:, 3]) / 2
    ref = np.linalg.norm((p - rp[:, None]) - (t - rt[:, None]), axis=-1).mean(-1)
    np.testing.assert_allclose(PM.mpjpe_3d(p, t), ref, rtol=1e-5)
    np.testing.assert_allclose(PM.mpjpe_3d(p, t, root=0),
                               np.linalg.norm((p - p[:, :1]) - (t - t[:, :1]), axis=-1).mean(-1), rtol=1e-5)
    np.testing.assert_allclose(PM.mpjpe_3d(p, t, root=None), np.linalg.norm(p - t, axis=-1).mean(-1), rtol=1e-5)


def test_pa_mpjpe(rng):
    t = rng.normal(size=(6, 24, 3))
    rot = Rotation.random(6, random_state=1).as_matrix()
    moved = 1.7 * np.einsum("bij,bnj->bni", rot, t) + rng.normal(size=(6, 1, 3))
    np.testing.assert_allclose(PM.pa_mpjpe(moved, t), 0.0, atol=1e-5)  # similarity copies: 0
    mirrored = t * np.array([-1.0, 1.0, 1.0])
    assert np.all(np.asarray(PM.pa_mpjpe(mirrored, t)) > 0.1)  # no reflection allowed
    p = t + 0.1 * rng.normal(size=t.shape)
    ref = np.array([np.linalg.norm(np_procrustes(p[i], t[i]) - t[i], axis=-1).mean() for i in range(6)])
    np.testing.assert_allclose(PM.pa_mpjpe(p, t), ref, rtol=1e-4)
    with pytest.raises(ValueError, match="pa_mpjpe"):
        PM.pa_mpjpe(p[..., :2], t[..., :2])


def test_pve_t_sc(small_model, rng):
    import smpl

    b = rng.normal(size=(3, 10)).astype(np.float32)
    assert np.allclose(PM.pve_t_sc(small_model, b, b), 0.0, atol=1e-6)
    b2 = rng.normal(size=(3, 10)).astype(np.float32)
    zero = np.zeros((3, 24, 3), np.float32)
    vp = np.asarray(smpl.forward(small_model, b2, zero).vertices, np.float64)
    vt = np.asarray(smpl.forward(small_model, b, zero).vertices, np.float64)
    vp -= vp.mean(1, keepdims=True)
    vt -= vt.mean(1, keepdims=True)
    sc = np.sqrt((vt ** 2).sum(-1).mean(-1) / (vp ** 2).sum(-1).mean(-1))
    ref = np.linalg.norm(vp * sc[:, None, None] - vt, axis=-1).mean(-1)
    np.testing.assert_allclose(PM.pve_t_sc(small_model, b2, b), ref, rtol=1e-4)


def test_pve_t_sc_ignores_a_uniform_scale():
    """A model whose betas only scale the mesh: any two betas give the same scaled shape."""
    import smpl

    v = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    dirs = np.zeros((50, 3, 10), np.float32)
    dirs[:, :, 0] = v  # beta 0 scales the template by (1 + beta0)
    from smpl.testing import random_model_arrays

    a = random_model_arrays(seed=0, num_vertices=50, num_betas=10)
    m = smpl.BodyModel.create(v_template=v, shapedirs=dirs, j_regressor=a["J_regressor"], lbs_weights=a["weights"],
                              faces=a["f"], parents=a["kintree_table"][0])
    b1, b2 = np.zeros((1, 10), np.float32), np.zeros((1, 10), np.float32)
    b2[0, 0] = 0.6
    np.testing.assert_allclose(PM.pve_t_sc(m, b2, b1), 0.0, atol=1e-6)
    assert float(PM.mpjpe_3d(np.asarray(smpl.forward(m, b2, np.zeros((1, 24, 3))).vertices),
                             np.asarray(smpl.forward(m, b1, np.zeros((1, 24, 3))).vertices), root=None)[0]) > 0.1


def test_keypoint_errors_pck_over_all_joints_and_the_papers_limb_subset():
    from patient_jax.metrics import LIMB_JOINTS, keypoint_errors

    rs = np.random.default_rng(3)
    gt = rs.uniform(0, 200, (5, 14, 2))
    gt[:, 8] = [100.0, 50.0]  # R_Shoulder
    gt[:, 3] = [100.0, 150.0]  # L_Hip: torso 100 px, PCK@0.3 radius 30 px
    off = np.zeros((5, 14, 2))
    off[:, :, 0] = np.where(np.arange(14) % 3 == 0, 40.0, 10.0)  # every third joint beyond 30 px
    e = keypoint_errors(gt + off, gt)
    hit = (np.arange(14) % 3 != 0).astype(float)
    np.testing.assert_allclose(e["pck03"], hit.mean())
    np.testing.assert_allclose(e["pck03_limbs"], hit[:LIMB_JOINTS].mean())
    np.testing.assert_allclose(e["mpjpe_px"], off[..., 0].mean(1))
    assert LIMB_JOINTS == 12
