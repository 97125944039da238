"""`patient_jax.refine` (`infer.fitting`): recovery on a noiseless synthetic frame, its terms, its errors.

The frame is made here: the open body lying supine on a flat mattress under a camera looking
straight down (half SLP's resolution), its depth rasterized (`data_synth.render`) over the
mattress plane, no noise, no cover; the 2D keypoints are the true ones projected."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt, map_coordinates, minimum_filter

import smpl
from data_synth import render
from data_synth.poses import euler_to_matrix
from patient_jax.infer import fitting as F
from patient_jax.xla import jit
from patient_jax.geometry.camera import keypoint_box
from patient_jax.geometry.table import table_from_extrinsics
from patient_jax.infer.types import Prediction
from smpl.rotations import axis_angle_to_matrix, matrix_to_axis_angle

H, W = 256, 212
K = np.array([[183.9, 0, 104.0], [0, 183.9, 129.8], [0, 0, 1]], np.float32)
CAM_HEIGHT = 2.0
CFG = F.RefineConfig(steps=60, points=160, grid=40, vertex_stride=6, surfaces="height")


def _camera_params(body, betas, pose_table, transl_table, R, t):
    """SMPL parameters in the camera frame for a body posed in the table frame."""
    j0 = np.asarray(smpl.rest_joints(body, betas)[0])
    root = R @ np.asarray(axis_angle_to_matrix(pose_table[0]))
    pose = np.concatenate([np.asarray(matrix_to_axis_angle(root))[None], pose_table[1:]])
    return pose.astype(np.float32), (R @ (j0 + transl_table) + t - j0).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    body = smpl.load("open")
    rng = np.random.default_rng(3)
    betas = (0.5 * rng.normal(size=10)).astype(np.float32)
    pose = np.zeros((24, 3), np.float32)
    pose[0] = [-np.pi / 2, 0, 0]  # supine, head towards -z
    pose[16], pose[17] = [0, 0, -1.2], [0, 0, 1.2]  # arms down by the sides
    pose[4], pose[5] = [0.3, 0, 0], [0.2, 0, 0]  # knees a little bent
    o = smpl.forward(body, betas, pose)
    v = np.asarray(o.vertices)
    transl = np.array([-o.joints[0, 0], -v[:, 1].min(), -0.1 - o.joints[0, 2]], np.float32)
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)  # looking down, image up = head end
    t = -R @ np.array([0, CAM_HEIGHT, 0], np.float32)
    pc, tc = _camera_params(body, betas, pose, transl, R, t)
    oc = smpl.forward(body, betas, pc, tc)
    r = jax.jit(lambda vc: render.rasterize(vc, body.faces, K, (H, W)))(oc.vertices)
    depth = np.where(np.asarray(r["mask"]), np.minimum(np.asarray(r["depth"]), CAM_HEIGHT), CAM_HEIGHT)
    rgbd = np.concatenate([np.full((H, W, 3), 0.5, np.float32), depth[..., None].astype(np.float32)], -1)
    kp3 = np.asarray(smpl.keypoints(body, oc))
    kp2 = kp3[:, :2] / kp3[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    truth = dict(pose=pc, transl=tc, betas=betas, joints=np.asarray(oc.joints), kp2=kp2.astype(np.float32))
    return body, rgbd, truth


def _prediction(body, pose, betas, transl, kp2):
    o = smpl.forward(body, betas, pose, transl)
    kp = jnp.asarray(kp2)
    return Prediction(keypoints=kp, confidence=jnp.ones(14), keypoints_rgb=kp, keypoints_depth=kp,
                      score=jnp.float32(0.5), box=keypoint_box(kp, 1.2), presence=jnp.float32(1.0),
                      pose=jnp.asarray(pose), betas=jnp.asarray(betas), transl=jnp.asarray(transl),
                      vertices=o.vertices, joints3d=o.joints, keypoints3d=smpl.keypoints(body, o))


@pytest.fixture(scope="module")
def fitted(scene):
    body, rgbd, truth = scene
    rng = np.random.default_rng(0)
    pose = truth["pose"].copy()
    pose[1:] += rng.normal(0, 0.08, (23, 3)).astype(np.float32)
    pose[0] = np.asarray(matrix_to_axis_angle(axis_angle_to_matrix(pose[0]) @ axis_angle_to_matrix(
        jnp.array([0.0, 0.0, 0.06]))))
    # the shape starts right (the betas are barely observable in one view; the test is about pose
    # and placement), the translation 5.8 cm off, the root turned 0.06 rad, every joint N(0, 0.08) rad off
    start = _prediction(body, pose, truth["betas"], truth["transl"] + np.array([0.03, -0.03, 0.04], np.float32),
                        truth["kp2"])
    n0 = F.TRACES["refine"]
    out, aux = F.refine(body, start, rgbd, K, CFG)
    out2, _ = F.refine(body, start, rgbd, K, CFG)  # the same shapes and config: no new trace
    # another weight and learning rate (values, not structure: no new trace either), which the fit uses
    other = dataclasses.replace(CFG, w_keypoints=0.5, lr_pose=0.01)
    out3, aux3 = F.refine(body, start, rgbd, K, other)
    total = sum(getattr(other, "w_" + k) * float(aux3["after"][k]) for k in F.TERMS)
    assert total == pytest.approx(float(aux3["after"]["total"]), rel=1e-5)
    assert np.abs(np.asarray(out3.vertices) - np.asarray(out.vertices)).max() > 1e-4
    return start, out, aux, F.TRACES["refine"] - n0, out2


def test_refine_recovers_a_perturbed_start_on_a_noiseless_frame(scene, fitted):
    body, _, truth = scene
    start, out, aux, traces, out2 = fitted
    # the translation: where it puts the root joint, within 1 cm (it started 5.8 cm off); `transl`
    # itself moves with the betas' rest pelvis (smplx semantics)
    assert np.linalg.norm(np.asarray(start.joints3d[0]) - truth["joints"][0]) > 0.05
    assert np.linalg.norm(np.asarray(out.joints3d[0]) - truth["joints"][0]) < 0.01
    # the pose, by where it puts the joints (the angles themselves are not all observable: a
    # limb's twist about its own axis barely moves its surface, and the pose prior holds the fit
    # near its start, as it holds it near the regressor's estimate): the root-aligned joint error
    # falls by more than half and ends under 2.5 cm (a limb's radius), from about 6 cm
    def aligned(j):
        return np.linalg.norm((j - j[:1]) - (truth["joints"] - truth["joints"][:1]), axis=-1).mean()

    e0, e1 = aligned(np.asarray(start.joints3d)), aligned(np.asarray(out.joints3d))
    assert e1 < 0.45 * e0 and e1 < 0.025, (e0, e1)
    # its outputs are consistent: smplx semantics, as predict's
    o = smpl.forward(body, out.betas, out.pose, out.transl)
    np.testing.assert_allclose(o.vertices, out.vertices, atol=2e-4)
    # a second call of the same shapes did not trace again, and gives the same result; nor did a
    # config that differs in its values only
    assert traces == 1
    np.testing.assert_allclose(out2.vertices, out.vertices, atol=1e-6)


def test_refine_lowers_its_own_loss(fitted):
    _, _, aux, _, _ = fitted
    assert float(aux["after"]["total"]) < 0.5 * float(aux["before"]["total"])
    assert float(aux["after"]["depth"]) < float(aux["before"]["depth"])
    curve = np.asarray(aux["curve"])
    # the kernel narrows over the first half (the total is not comparable across it), then holds: from
    # there on the loss falls
    assert curve.shape == (CFG.steps,) and curve[-1] < curve[CFG.steps // 2]
    # the total is the weighted sum of the reported terms
    total = sum(getattr(CFG, "w_" + k) * float(aux["after"][k]) for k in F.TERMS)
    assert total == pytest.approx(float(aux["after"]["total"]), rel=1e-5)
    assert CFG.w_facing == 0 and float(aux["after"]["facing"]) == 0.0  # no facing head: the term is 0


def test_free_space_is_zero_behind_the_surface_and_positive_in_front():
    depth = np.full((40, 30), 2.0, np.float32)
    depth[5, 5] = 0.0  # missing
    Kt = np.array([[50.0, 0, 15.0], [0, 50.0, 20.0], [0, 0, 1]], np.float32)

    def at(u, v, z):  # a camera-frame point projecting to pixel (u, v) at depth z
        return [(u - 15.0) / 50.0 * z, (v - 20.0) / 50.0 * z, z]

    pts = np.array([at(10, 10, 2.3), at(10, 10, 2.0), at(12, 30, 1.85), at(5, 5, 1.0), at(100, 10, 1.0)], np.float32)
    ahead = np.asarray(F.free_space(pts, depth, Kt))
    np.testing.assert_allclose(ahead, [0.0, 0.0, 0.15, 0.0, 0.0], atol=1e-6)  # behind, on, in front, missing, off
    np.testing.assert_allclose(F.free_space(pts, depth, Kt, margin=0.05)[2], 0.10, atol=1e-6)
    # the silhouette window: the nearest valid depth within the radius, as scipy's minimum filter
    rng = np.random.default_rng(1)
    d = rng.uniform(1.5, 2.5, (30, 20)).astype(np.float32)
    d[rng.uniform(size=d.shape) < 0.2] = 0
    ref = minimum_filter(np.where(d > 0, d, np.inf), size=5, mode="constant", cval=np.inf)
    np.testing.assert_allclose(F.nearest_depth(d, 2), np.where(np.isfinite(ref), ref, 0), atol=1e-7)


def test_euler_decomposition_inverts_the_samplers_convention():
    ang = np.random.default_rng(2).uniform(-1.2, 1.2, (50, 3)).astype(np.float32)
    R = np.asarray(euler_to_matrix(ang))
    np.testing.assert_allclose(F.euler_from_matrix(R), ang, atol=2e-5)


def test_refine_bad_inputs(scene, fitted):
    body, rgbd, _ = scene
    start = fitted[0]
    with pytest.raises(ValueError, match="Prediction"):
        F.refine(body, {"pose": 0}, rgbd, K)
    with pytest.raises(ValueError, match="BodyModel"):
        F.refine("open", start, rgbd, K)
    with pytest.raises(ValueError, match="holds 1 frame"):
        F.refine(body, start, np.stack([rgbd, rgbd]), K)
    with pytest.raises(ValueError, match="4 channels"):
        F.refine(body, start, rgbd[..., :3], K)
    with pytest.raises(ValueError, match="rgbd must be a concrete array"):  # its values cannot be checked
        jax.jit(lambda x: F.refine(body, start, x, K)[1]["points"])(rgbd)
    with pytest.raises(ValueError, match="intrinsics"):
        F.refine(body, start, rgbd, np.eye(2))
    bad = dataclasses.replace(start, vertices=start.vertices[:100])
    with pytest.raises(ValueError, match="does not fit the body model"):
        F.refine(body, bad, rgbd, K)
    with pytest.raises(ValueError, match="TablePlane"):
        F.refine(body, start, rgbd, K, table=(np.zeros(3), 0.0))
    from patient_jax.isocenter import table_from_extrinsics

    tab = table_from_extrinsics(np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="2 tables for 1 frame"):
        F.refine(body, start, rgbd, K, table=[tab, tab])
    with pytest.raises(ValueError, match="RefineConfig"):
        F.refine(body, start, rgbd, K, config={"steps": 3})
    with pytest.raises(ValueError, match="w_depth"):
        F.RefineConfig(w_depth=-1.0)
    with pytest.raises(ValueError, match="steps"):
        F.RefineConfig(steps=-1)
    with pytest.raises(ValueError, match="depth_sigma"):
        F.RefineConfig(depth_sigma=0.0)
    with pytest.raises(ValueError, match="outline_sigma must be > 0"):
        F.RefineConfig(outline_sigma=0.0)
    with pytest.raises(ValueError, match="w_outline must be finite and >= 0"):
        F.RefineConfig(w_outline=-0.1)
    with pytest.raises(ValueError, match="betas_cover"):
        F.RefineConfig(betas_cover=-1.0)
    with pytest.raises(ValueError, match="w_sink"):
        F.RefineConfig(w_sink=float("nan"))
    for name in ("cover_window", "free_window", "free_head_window"):
        with pytest.raises(ValueError, match=f"{name} must be >= 0"):
            F.RefineConfig(**{name: -1})
    for bad in (1.5, -2.0, float("nan")):
        with pytest.raises(ValueError, match=r"free_head_facing is a cosine, in \[-1, 1\]"):
            F.RefineConfig(free_head_facing=bad)
    for bad in (-0.01, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="free_head_reach must be finite and >= 0"):
            F.RefineConfig(free_head_reach=bad)


def test_the_kernel_is_annealed_as_documented(fitted):
    # sigma: linear from depth_sigma_start at step 0 to depth_sigma at step (steps - 1) / 2, then held
    sig = np.asarray(fitted[2]["sigma"])
    i = np.arange(CFG.steps)
    ref = np.where(i <= (CFG.steps - 1) / 2,
                   CFG.depth_sigma_start + (CFG.depth_sigma - CFG.depth_sigma_start) * i / ((CFG.steps - 1) / 2),
                   CFG.depth_sigma)
    np.testing.assert_allclose(sig, ref, rtol=1e-5)
    assert sig[0] > sig[-1]  # wide first, then narrow: never the reverse


def test_the_vertices_held_at_the_table_are_the_weighing_terms_own(scene, fitted):
    # aux["contact"] (drawn by side_view): the vertices a table term holds, checked against numpy's
    # heights of the fitted mesh over the fitted plane
    body, rgbd, _ = scene
    start, out, aux, _, _ = fitted

    def lowest(o, a, among):
        n, off = np.asarray(a["table_normal"], np.float64), float(a["table_offset"])
        h = np.asarray(o.vertices, np.float64) @ n + off
        idx = np.asarray(a["contact"])
        assert idx.shape == (CFG.contact_vertices,) and len(set(idx.tolist())) == CFG.contact_vertices
        assert among[idx].all()
        # they are the lowest `contact_vertices` of `among` (up to float32 ties)
        assert h[idx].max() <= np.sort(h[among])[CFG.contact_vertices - 1] + 1e-6

    # the defaults: w_contact 0, w_sink > 0: the sink term's lowest trunk vertices
    assert CFG.w_contact == 0 and CFG.w_sink > 0
    trunk = np.asarray(F.trunk_mask(body))
    lowest(out, aux, trunk)
    # the contact term weighing: the lowest of every vertex (a value field: no new compile)
    oc, ac = F.refine(body, start, rgbd, K, dataclasses.replace(CFG, w_contact=0.02))
    lowest(oc, ac, np.ones_like(trunk))
    # neither: nothing is held, -1
    _, an = F.refine(body, start, rgbd, K, dataclasses.replace(CFG, w_sink=0.0))
    np.testing.assert_array_equal(np.asarray(an["contact"]), -1)


def test_the_keypoint_term_counts_only_confident_keypoints(scene, fitted):
    body, rgbd, _ = scene
    start = fitted[0]
    conf = np.ones(14, np.float32)
    conf[[0, 5, 6, 11]] = 0.0  # the ankles and wrists: no confidence
    kp = np.asarray(start.keypoints).copy()
    far = kp.copy()
    far[conf == 0] += 400.0  # moved far away: must not count
    a = dataclasses.replace(start, confidence=jnp.asarray(conf), keypoints=jnp.asarray(kp))
    b = dataclasses.replace(start, confidence=jnp.asarray(conf), keypoints=jnp.asarray(far))
    ka = float(F.refine(body, a, rgbd, K, CFG)[1]["before"]["keypoints"])
    kb = float(F.refine(body, b, rgbd, K, CFG)[1]["before"]["keypoints"])
    assert ka == pytest.approx(kb, abs=1e-7)
    # a numpy Geman-McClure mean over the confident joints, at the start's own keypoints
    k3 = np.asarray(start.keypoints3d)
    uv = k3[:, :2] / k3[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    e2 = np.sum((uv - kp) ** 2, -1)
    gm = e2 / (e2 + CFG.keypoint_sigma**2)
    assert gm[conf > 0].max() > 0.01  # the start's keypoints are off: the check is not trivially 0
    assert ka == pytest.approx(gm[conf > 0].mean(), rel=2e-3)


def test_the_outline_distance_against_scipy():
    """`distance_to_mask` is scipy's exact Euclidean distance transform of the mask's complement;
    `outline_distance` samples it bilinearly at each projection on the box's grid (scipy's
    `map_coordinates`, order 1, clamped), in px; its gradient moves a vertex toward the mask."""
    rng = np.random.default_rng(11)
    mask = np.zeros((23, 31), bool)
    mask[5:12, 8:20] = True
    mask[rng.random(mask.shape) < 0.03] = True
    d = np.asarray(F.distance_to_mask(mask))
    np.testing.assert_allclose(d, distance_transform_edt(~mask), atol=1e-4)
    assert np.all(np.asarray(F.distance_to_mask(np.zeros((4, 5), bool))) == 9.0)  # empty: G + W everywhere
    G = 16
    grid_mask = np.zeros((G, G), bool)
    grid_mask[4:10, 6:12] = True
    dist = F.distance_to_mask(grid_mask)
    box = np.array([30.0, 20.0, 64.0], np.float32)  # 4 px a cell
    uv = rng.uniform([25, 15], [100, 90], (40, 2)).astype(np.float32)  # some beyond the box: clamped
    z = rng.uniform(1.5, 2.5, 40).astype(np.float32)
    verts = np.concatenate([(uv - K[:2, 2]) / K[[0, 1], [0, 1]] * z[:, None], z[:, None]], -1)
    got = np.asarray(F.outline_distance(verts, dist, K, box))
    g = np.clip((uv - (box[:2] - 0.5)) / box[2] * G - 0.5, 0, G - 1)
    ref = map_coordinates(distance_transform_edt(~grid_mask), [g[:, 1], g[:, 0]], order=1, mode="nearest") * box[2] / G
    assert ref.max() > 20.0 and np.sum(ref == 0) > 0  # points both inside and well outside
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)
    # a vertex to the mask's right, in the box: moving it left (-x in this camera) brings it in
    v = np.array([[(30 + 4 * 14.5 - K[0, 2]) / K[0, 0] * 2.0, (20 + 4 * 7 - K[1, 2]) / K[1, 1] * 2.0, 2.0]], np.float32)
    grad = np.asarray(jax.grad(lambda x: F.outline_distance(x, dist, K, box).sum())(jnp.asarray(v)))
    assert grad[0, 0] > 0 and abs(grad[0, 1]) < 1e-3 * grad[0, 0]
    with pytest.raises(ValueError, match=r"mask must be \[rows, cols\]"):
        F.distance_to_mask(np.zeros((2, 3, 4), bool))
    with pytest.raises(ValueError, match=r"need vertices \[N, 3\] and a square distance grid"):
        F.outline_distance(verts[:, :2], dist, K, box)
    with pytest.raises(ValueError, match=r"need vertices \[N, 3\] and a square distance grid"):
        F.outline_distance(verts, dist[:, :5], K, box)


def test_the_cover_bound_by_hand():
    # a blanket at 15 cm above the table, 2.5 cm thick: the body may reach 12.5 cm
    h = np.array([0.10, 0.125, 0.13, 0.20], np.float32)
    np.testing.assert_allclose(F.cover_bound(h, 0.15, 0.025), [0.0, 0.0, 0.005, 0.075], atol=1e-7)
    np.testing.assert_allclose(F.cover_bound(0.2, np.array([0.3, 0.1]), 0.0), [0.0, 0.1], atol=1e-7)


def test_the_sink_and_table_terms_by_hand(scene):
    """The trunk's 4 lowest vertices may sink at most table_margin into the table: 0 for the body
    resting on the mattress (on its heels: the knees are bent, the trunk a few cm up), and for the
    trunk sunk 5 cm the Charbonnier of the excess (cm), from numpy heights and a numpy trunk mask.
    The table term, the body sunk 15 cm: the mean over the fit's vertices of the squared excess
    below `table_margin` (cm); with `table_gradient` "limbs_transl" its gradient reaches the
    limbs' rotations and the translation, never the root's orientation, the spine or the betas
    (differentiated through `refine_loss`: one compile for the three terms). `free_space` and
    `free_head`: the body lifted toward the camera and moved sideways, the free-space Charbonnier's
    mean over every vertex, and over the head's against its own, wider window (the head's vertices
    turned toward the camera, `free_head_facing`, by numpy's area-weighted normals; their excess
    saturated at `free_head_reach`). `outline`: the vertices beyond the patient's cells of the box's
    grid, by scipy's distance transform."""
    body, rgbd, truth = scene
    cfg = dataclasses.replace(CFG, table_gradient="limbs_transl", free_head_window=6, free_head_facing=0.3,
                              free_head_reach=0.05)
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)
    table = table_from_extrinsics(R, -R @ np.array([0, CAM_HEIGHT, 0], np.float32))
    lw = np.asarray(body.lbs_weights)
    trunk = lw[:, [smpl.SMPL_JOINT_NAMES.index(n) for n in ("Pelvis", "Spine1", "Spine2", "Spine3")]].sum(-1) >= 0.5

    def table_term(pose, transl, betas, pred):
        terms = F.refine_loss(body, dataclasses.replace(pred, pose=pose, transl=transl, betas=betas), rgbd, K, cfg,
                              table=table)
        return terms["table"], terms

    # one jit over the value and the gradient: every drop below reuses its one compile
    value_and_grad = jit(jax.value_and_grad(table_term, argnums=(0, 1, 2), has_aux=True))

    def at(drop, side=0.0):
        transl = truth["transl"] + np.array([side, 0, drop], np.float32)  # the camera looks down: +z is down
        pred = _prediction(body, truth["pose"], truth["betas"], transl, truth["kp2"])
        (_, terms), grads = value_and_grad(pred.pose, pred.transl, pred.betas, pred)
        return pred, terms, [np.asarray(g) for g in grads]

    drop = 0.0
    for case in ("resting", "sunk"):
        pred, terms, _ = at(drop)
        h = CAM_HEIGHT - np.asarray(pred.vertices, np.float64)[:, 2]
        low = np.sort(h[trunk])[:CFG.contact_vertices].mean()
        ref = np.sqrt(1.0 + (max(-low - CFG.table_margin, 0.0) / 0.01) ** 2) - 1.0
        if case == "resting":
            assert low > -CFG.table_margin and float(terms["sink"]) == 0.0
            drop = low + 0.05  # the trunk's lowest 5 cm under the table next
        else:
            assert low == pytest.approx(-0.05, abs=1e-4) and ref > 2.0  # 4 cm beyond the margin
            assert float(terms["sink"]) == pytest.approx(ref, rel=1e-3)
    pred, terms, (g_pose, g_transl, g_betas) = at(0.15)
    h = CAM_HEIGHT - np.asarray(pred.vertices, np.float64)[::CFG.vertex_stride, 2]
    ref = np.mean((np.maximum(-h - CFG.table_margin, 0.0) / 0.01) ** 2)
    value = float(terms["table"])
    assert ref > 1.0 and value == pytest.approx(ref, rel=1e-3)
    g = np.abs(g_pose).sum(-1)
    assert np.all(g[[smpl.SMPL_JOINT_NAMES.index(n) for n in ("Pelvis", "Spine1", "Spine2", "Spine3")]] == 0.0), g
    assert np.all(g_betas == 0.0)
    limbs = [smpl.SMPL_JOINT_NAMES.index(n) for n in ("L_Hip", "R_Hip", "L_Shoulder", "R_Shoulder")]
    assert g[limbs].max() > 1e-3 * value, g
    assert g_transl[2] > 1e-3 * value, g_transl  # the term falls as the body rises (up is -z in this camera)
    # free_space and free_head: the body lifted 10 cm towards the camera and moved 6 cm sideways; each
    # vertex in front of the nearest valid depth within free_window px (free_head: its own
    # free_head_window, over the head's vertices, skinned at least half to the neck and head), from
    # numpy and scipy
    pred, terms, _ = at(-0.10, 0.06)
    lw_head = lw[:, [smpl.SMPL_JOINT_NAMES.index(n) for n in ("Neck", "Head")]].sum(-1) >= 0.5
    v = np.asarray(pred.vertices, np.float64)[::CFG.vertex_stride]
    head = lw_head[::CFG.vertex_stride]
    d = rgbd[..., 3]
    u = np.round(K[0, 0] * v[:, 0] / v[:, 2] + K[0, 2]).astype(int)
    w = np.round(K[1, 1] * v[:, 1] / v[:, 2] + K[1, 2]).astype(int)

    def charbonnier_ahead(window, reach=None):
        near = minimum_filter(np.where(d > 0, d, np.inf), size=2 * window + 1, mode="constant", cval=np.inf)
        obs = near[np.clip(w, 0, H - 1), np.clip(u, 0, W - 1)]
        ok = (u >= 0) & (u < W) & (w >= 0) & (w < H) & np.isfinite(obs)
        ahead = np.where(ok, np.maximum(np.where(ok, obs, 0) - v[:, 2] - CFG.free_margin, 0.0), 0.0)
        if reach is not None:  # free_head_reach: the excess saturated, reach * tanh(excess / reach)
            ahead = reach * np.tanh(ahead / reach)
        return ahead, np.sqrt(1.0 + (ahead / CFG.free_sigma) ** 2) - 1.0

    ahead, charb = charbonnier_ahead(cfg.free_window)
    _, charb_head = charbonnier_ahead(cfg.free_head_window)
    _, charb_reach = charbonnier_ahead(cfg.free_head_window, cfg.free_head_reach)
    assert head.sum() > 50 and ahead[head].mean() > 0.05  # most of the head stands in front
    # the wider window spares the rim moved off the head over the table (its depth 10 cm and more behind)
    assert charb_head[head].mean() < 0.8 * charb[head].mean()
    # the head's vertices whose area-weighted normal (every face's cross product summed at its corners)
    # has a cosine to the camera of at least free_head_facing
    vf = np.asarray(pred.vertices, np.float64)
    f = np.asarray(body.faces)
    fn = np.cross(vf[f[:, 1]] - vf[f[:, 0]], vf[f[:, 2]] - vf[f[:, 0]])
    vn = np.zeros_like(vf)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    vn = vn[::CFG.vertex_stride]
    toward = -np.sum(vn * v, -1) / (np.linalg.norm(vn, axis=-1) * np.linalg.norm(v, axis=-1))
    turned = head & (toward >= cfg.free_head_facing)
    assert 20 < turned.sum() < head.sum() - 20  # the threshold leaves out the head's rim and underside
    # (4% here: 10x the tolerance below, so the unmasked mean fails it)
    assert abs(charb_head[turned].mean() - charb_head[head].mean()) > 0.01 * charb_head[head].mean()
    # the saturation at free_head_reach (5 cm, the head 10 cm in front): a quarter and more off the plain mean
    assert charb_reach[turned].mean() < 0.75 * charb_head[turned].mean()
    assert float(terms["free_head"]) == pytest.approx(charb_reach[turned].mean(), rel=1e-3)
    assert float(terms["free_space"]) == pytest.approx(charb.mean(), rel=1e-3)
    # outline: the box's sample grid (cell centres, rounded to pixels), the patient's cells those more
    # than fg_height above the table (surfaces "height") or without depth, scipy's distance transform of
    # the rest, sampled bilinearly at each fit vertex, in px less one cell, Charbonnier (outline_sigma)
    G, box = cfg.grid, np.asarray(pred.box, np.float64)
    c = box[:2, None] - 0.5 + (np.arange(G) + 0.5) / G * box[2]  # [2, G]
    ix, iy = np.meshgrid(np.round(c[0]).astype(int), np.round(c[1]).astype(int))
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    z = np.where(inside, d[np.clip(iy, 0, H - 1), np.clip(ix, 0, W - 1)], 0.0)
    pts = np.stack([(ix - K[0, 2]) / K[0, 0] * z, (iy - K[1, 2]) / K[1, 1] * z, z], -1)
    hgt = pts @ np.asarray(table.normal, np.float64) + table.offset
    valid = inside & (z > 0)
    shows = (valid & (hgt > cfg.fg_height) & (hgt < 1.0)) | ~valid
    uv = np.stack([K[0, 0] * v[:, 0] / v[:, 2] + K[0, 2], K[1, 1] * v[:, 1] / v[:, 2] + K[1, 2]], -1)
    g = np.clip((uv - (box[:2] - 0.5)) / box[2] * G - 0.5, 0, G - 1)
    off = map_coordinates(distance_transform_edt(~shows), [g[:, 1], g[:, 0]], order=1, mode="nearest") * box[2] / G
    off = np.maximum(off - box[2] / G, 0.0)
    assert 0.05 < np.mean(off > 0) < 0.5  # moved 6 cm sideways: the body's edge on that side hangs out
    ref = np.mean(np.sqrt(1.0 + (off / cfg.outline_sigma) ** 2) - 1.0)
    assert float(terms["outline"]) == pytest.approx(ref, rel=1e-3)
    ref_head = np.mean((np.sqrt(1.0 + (off / cfg.outline_sigma) ** 2) - 1.0)[head])
    assert abs(ref_head - ref) > 0.05 * ref  # the head's own mean, not the body's
    assert float(terms["outline_head"]) == pytest.approx(ref_head, rel=1e-3)


def test_mirror_pose_swaps_the_sides_and_is_an_involution():
    rng = np.random.default_rng(5)
    p = rng.normal(0, 0.4, (24, 3)).astype(np.float32)
    m = np.asarray(F.mirror_pose(p))
    np.testing.assert_allclose(m[0], p[0])  # the root's orientation is kept
    # L_Shoulder (16) takes R_Shoulder's (17) rotation, mirrored: (x, -y, -z)
    np.testing.assert_allclose(m[16], p[17] * [1, -1, -1], atol=1e-7)
    np.testing.assert_allclose(m[3], p[3] * [1, -1, -1], atol=1e-7)  # Spine1 has no partner
    np.testing.assert_allclose(F.mirror_pose(m), p, atol=1e-7)


def test_a_start_turned_over_is_recovered_by_the_hypotheses(scene, fitted):
    """predict's body turned half a turn about its long axis (prone for a supine patient: left and
    right swap sides in the image), which a local fit cannot undo; and its mirror image."""
    body, rgbd, truth = scene
    start = fitted[0]

    def aligned(j):
        return np.linalg.norm((j - j[:1]) - (truth["joints"] - truth["joints"][:1]), axis=-1).mean()

    j = np.asarray(start.joints3d)
    axis = j[15] - j[0]
    axis[2] = 0.0  # in the table's plane (the camera looks straight down its normal)
    axis /= np.linalg.norm(axis)
    pose = np.asarray(start.pose).copy()
    pose[0] = np.asarray(matrix_to_axis_angle(axis_angle_to_matrix(jnp.asarray(axis * np.pi))
                                              @ axis_angle_to_matrix(jnp.asarray(pose[0]))))
    o = smpl.forward(body, start.betas, pose, start.transl)
    turned = dataclasses.replace(start, pose=jnp.asarray(pose), vertices=o.vertices, joints3d=o.joints,
                                 keypoints3d=smpl.keypoints(body, o))
    assert aligned(np.asarray(turned.joints3d)) > 0.15  # far off
    out, aux = F.refine(body, turned, rgbd, K, CFG)
    # kept: the hypothesis turned back (half a turn: k = orientations / 2), mirrored or not
    assert CFG.orientations in (2, 4)
    assert int(aux["hypothesis"]) % CFG.orientations == CFG.orientations // 2, np.asarray(aux["hypothesis_loss"])
    assert aligned(np.asarray(out.joints3d)) < 0.03
    # both fitted starts are reported: the kept one (the other start, index 1) is the result, its
    # terms' weighted sum its final objective; the first is the local fit from predict's start
    # alone (what refine without hypotheses returns), and it stays turned over, far off
    fk = np.asarray(aux["fit_keypoints3d"])
    shared = np.asarray(aux["fit_loss"]) - CFG.w_pose * np.asarray(aux["fit_terms"]["pose"])  # select_on_pose off
    assert fk.shape == (2, 14, 3) and int(np.argmin(shared if not CFG.select_on_pose else aux["fit_loss"])) == 1
    np.testing.assert_allclose(fk[1], np.asarray(out.keypoints3d), atol=1e-5)
    k_true = np.asarray(smpl.keypoints(body, smpl.forward(body, truth["betas"], truth["pose"], truth["transl"])))
    assert np.linalg.norm((fk[0] - fk[0].mean(0)) - (k_true - k_true.mean(0)), axis=-1).mean() > 0.1
    total = sum(getattr(CFG, "w_" + k) * np.asarray(aux["fit_terms"][k]) for k in F.TERMS)
    np.testing.assert_allclose(total, np.asarray(aux["fit_loss"]), rtol=1e-5)
    # start_margin: the other start must be lower than (1 - margin) x predict's; the fits do not depend on
    # it (a value: no new compile), so a margin past their ratio keeps predict's start, one short of it the other
    ratio = shared[1] / shared[0]
    assert ratio < 0.8, shared  # measured 0.61
    # the other start here is turned (half a turn), so turn_margin counts the same way
    for field in ("start_margin", "turn_margin"):
        for margin, kept in ((1.0 - 0.9 * ratio, 0), (1.0 - 1.1 * ratio, 1)):
            o_m, a_m = F.refine(body, turned, rgbd, K, dataclasses.replace(CFG, **{field: margin}))
            assert (int(a_m["hypothesis"]) != 0) == bool(kept), (field, margin, np.asarray(a_m["fit_loss"]))
            np.testing.assert_allclose(np.asarray(o_m.keypoints3d), fk[kept], atol=1e-4)
    for bad in ({"start_margin": 1.0}, {"turn_margin": -0.1}, {"turn_margin": float("nan")}):
        with pytest.raises(ValueError, match="start_margin and turn_margin"):
            F.RefineConfig(**bad)
    # a start mirrored left-right (the arms' and legs' poses swapped) ends near the truth too
    m = np.asarray(F.mirror_pose(start.pose))
    om = smpl.forward(body, start.betas, m, start.transl)
    mirrored = dataclasses.replace(start, pose=jnp.asarray(m), vertices=om.vertices, joints3d=om.joints,
                                   keypoints3d=smpl.keypoints(body, om))
    assert aligned(np.asarray(F.refine(body, mirrored, rgbd, K, CFG)[0].joints3d)) < 0.03


def test_lift_start_moves_a_sunk_start_out_of_the_table(scene, fitted):
    """`lift_start` 1: each start is moved up along the table's normal, before the fit, by the depth its
    trunk's lowest vertices sink. A start moved 15 cm down into the table (its sink measured here by hand
    from its mesh) then fits to a lower objective; the rigidly aligned other start, already on the table,
    fits exactly as without the lift; `before` stays the start as given."""
    body, rgbd, truth = scene
    start, aux0 = fitted[0], fitted[2]  # the fixture's fit of this start: its table plane
    n = np.asarray(aux0["table_normal"], np.float64)
    sunk_start = dataclasses.replace(start, transl=jnp.asarray(np.asarray(start.transl) - 0.15 * n, jnp.float32))
    o = smpl.forward(body, sunk_start.betas, sunk_start.pose, sunk_start.transl)
    h = np.asarray(o.vertices) @ n + float(aux0["table_offset"])
    trunk = np.asarray(F.trunk_mask(body))
    assert -np.sort(h[trunk])[:CFG.contact_vertices].mean() - CFG.table_margin > 0.05  # its trunk sinks > 5 cm
    _, a0 = F.refine(body, sunk_start, rgbd, K, CFG)
    _, a1 = F.refine(body, sunk_start, rgbd, K, dataclasses.replace(CFG, lift_start=1.0))
    for k in a0["before"]:
        np.testing.assert_allclose(np.asarray(a0["before"][k]), np.asarray(a1["before"][k]), rtol=1e-5, atol=1e-7)
    assert float(a0["before"]["sink"]) > 1.0 and float(a0["before"]["table"]) > 1.0  # the start is penalised
    f0, f1 = np.asarray(a0["fit_loss"]), np.asarray(a1["fit_loss"])
    assert f1[0] < 0.95 * f0[0], (f0, f1)  # measured 0.402 -> 0.343
    np.testing.assert_allclose(f1[1], f0[1], rtol=1e-5)
    with pytest.raises(ValueError, match="lift_start"):
        F.RefineConfig(lift_start=1.5)


def test_start_kept_by_hand():
    """The other start against predict's, with hand values: it must be below (1 - start_margin)
    x predict's, and (1 - start_margin - turn_margin) x when it is turned (orientations 2:
    hypotheses 1 and 3 are turned, 2 is mirrored only)."""
    crit = [1.0, 0.7]
    for alt, sm, tm, want in ((2, 0.0, 0.0, 1), (1, 0.0, 0.0, 1), (2, 0.0, 0.5, 1), (1, 0.0, 0.5, 0), (3, 0.0, 0.5, 0),
                              (3, 0.0, 0.25, 1), (2, 0.31, 0.0, 0), (2, 0.29, 0.0, 1), (1, 0.2, 0.2, 0),
                              (1, 0.2, 0.05, 1)):
        assert int(F.start_kept(crit, alt, 2, sm, tm)) == want, (alt, sm, tm)
    assert int(F.start_kept(crit, 1, 4, 0.0, 0.5)) == 0 and int(F.start_kept(crit, 4, 4, 0.0, 0.5)) == 1
    assert int(F.start_kept([1.0, 1.0], 2, 2, 0.0, 0.0)) == 0  # a tie keeps predict's


def _constant_facing_head(value: float):
    """A facing head that says `value` for any crop: every weight 0 but the output's bias."""
    from patient_jax import models as M
    from patient_jax.infer.facing import FACING_CHANNELS, FacingHead

    v = M.FacingNetTiny().init(jax.random.PRNGKey(0), jnp.zeros((1, 16, 16, FACING_CHANNELS)))
    p = jax.tree.map(jnp.zeros_like, v["params"])
    p["output"]["bias"] = jnp.full((1,), np.arctanh(value), jnp.float32)
    return FacingHead(params=p, width=4, size=16)


def test_the_facing_evidence_weighs_the_starts(scene, fitted):
    """The frame is supine (the face up, to the camera). A head that agrees keeps predict's start; one
    that says face down, weighted heavily, makes refine keep the start turned over (half a turn),
    although the depth fits predict's better; the caller's own estimate (`facing=`) acts the same. The term is (cos - estimate)^2, cos the fitted head's
    forward axis against the table's normal, from a numpy rotation chain. With `select_on_pose` off,
    the starts are compared on the objective less their pose priors."""
    from scipy.spatial.transform import Rotation

    body, rgbd, _ = scene
    start = fitted[0]
    cfg = dataclasses.replace(CFG, w_facing=10.0, select_on_pose=False)
    chain = [smpl.SMPL_JOINT_NAMES.index(n) for n in ("Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "Head")]
    n0 = F.TRACES["refine"]
    for value, turned in ((0.95, False), (-0.95, True)):
        out, aux = F.refine(body, start, rgbd, K, cfg, facing_head=_constant_facing_head(value))
        assert float(aux["facing"]) == pytest.approx(value, abs=1e-5)
        assert (int(aux["hypothesis"]) % cfg.orientations == cfg.orientations // 2) == turned, np.asarray(
            aux["fit_loss"])
        # without select_on_pose the kept start is the lower objective less the pose prior
        shared = np.asarray(aux["fit_loss"]) - cfg.w_pose * np.asarray(aux["fit_terms"]["pose"])
        kept = int(np.argmin(shared))
        np.testing.assert_allclose(np.asarray(aux["fit_keypoints3d"])[kept], np.asarray(out.keypoints3d), atol=1e-5)
        Rg = np.eye(3)
        for j in chain:
            Rg = Rg @ Rotation.from_rotvec(np.asarray(out.pose[j], np.float64)).as_matrix()
        n = np.asarray(aux["table_normal"], np.float64)
        assert n @ [0, 0, -1] > 0.99  # the mattress fit's normal: up, to the camera
        cos = Rg[:, 2] @ n
        assert (cos > 0.5) != turned, cos
        assert float(aux["after"]["facing"]) == pytest.approx((cos - value) ** 2, abs=1e-4)
        # the same estimate given by the caller (a patient position from the scanner): the same fit
        own, aux_own = F.refine(body, start, rgbd, K, cfg, facing=value)
        assert int(aux_own["hypothesis"]) == int(aux["hypothesis"]) and float(aux_own["facing"]) == pytest.approx(value)
        np.testing.assert_allclose(np.asarray(own.vertices), np.asarray(out.vertices), atol=1e-5)
    # the estimate is data, not structure: with the fixture's shapes and switches, no compile beyond its own
    assert F.TRACES["refine"] == n0
    for bad in (1.5, [0.5, 0.5], float("nan")):
        with pytest.raises(ValueError, match=r"facing must be one number in \[-1, 1\]"):
            F.refine(body, start, rgbd, K, cfg, facing=bad)
    with pytest.raises(ValueError, match="facing_head must be a FacingHead, a name or a path, got int"):
        F.refine(body, start, rgbd, K, cfg, facing_head=3)
    with pytest.raises(ValueError, match="surface_head must be a SurfaceHead, a name or a path, got list"):
        F.refine(body, start, rgbd, K, dataclasses.replace(cfg, surfaces="head"), surface_head=[])
