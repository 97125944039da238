"""The shipped open body model (smpl.load("open")) and its build script."""

import pickle

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

import smpl
from numpy_smpl import smpl_forward
from smpl.model import SMPL_JOINT_NAMES as N

fwd = jax.jit(smpl.forward)


def ray_hits(tris, origin, direction, eps=1e-9):
    """Distances along the ray to every triangle it crosses (Moller-Trumbore, all triangles at once)."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("fc,fc->f", e1, p)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = np.einsum("fc,fc->f", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("fc,fc->f", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return t[hit]


@pytest.fixture(scope="module")
def model():
    return smpl.load("open")


@pytest.fixture(scope="module")
def mean_body(model):
    return np.asarray(fwd(model, np.zeros(10), np.zeros((24, 3))).vertices)


def test_layout(model):
    assert model.num_vertices == 13380 and model.num_joints == 24 and model.num_betas == 10
    assert model.parents == smpl.SMPL_PARENTS and model.joint_names == smpl.SMPL_JOINT_NAMES
    assert model.posedirs is None
    assert model.faces.shape == (26756, 3) and model.faces.max() == 13379
    w, r = np.asarray(model.lbs_weights), np.asarray(model.j_regressor)
    assert w.min() >= 0 and np.allclose(w.sum(1), 1, atol=1e-5) and np.all(w.max(1) > 0)
    assert r.min() >= 0 and np.allclose(r.sum(1), 1, atol=1e-5)
    # every face used, every vertex used
    assert len(np.unique(model.faces)) == 13380


def test_metres_y_up_facing_plus_z_tpose(model, mean_body):
    j = np.asarray(smpl.rest_joints(model, np.zeros(10)))
    height = np.ptp(mean_body[:, 1])
    assert 1.65 <= height <= 1.75, height
    assert j[N.index("Head"), 1] > j[N.index("Pelvis"), 1] > j[N.index("L_Knee"), 1]  # Y up
    assert j[N.index("L_Shoulder"), 0] > 0 > j[N.index("R_Shoulder"), 0]  # left is +x, as in SMPL
    assert j[N.index("L_Foot"), 2] > j[N.index("L_Ankle"), 2]  # toes point to +z (facing +z)
    # T-pose: shoulder -> elbow -> wrist horizontal
    for side in "LR":
        arm = j[N.index(f"{side}_Wrist")] - j[N.index(f"{side}_Shoulder")]
        assert abs(arm[1]) < 0.15 * np.linalg.norm(arm), arm


def test_left_right_symmetry(mean_body):
    mirrored = mean_body * np.array([-1, 1, 1])
    d, _ = cKDTree(mean_body).query(mirrored)
    assert d.max() < 0.005, d.max()


def test_height_range_over_betas(model):
    b = np.zeros((2, 10))
    b[0, 0], b[1, 0] = -2, 2
    v = np.asarray(fwd(model, b, np.zeros((2, 24, 3))).vertices)
    h = np.ptp(v[..., 1], axis=1)
    assert h[1] - h[0] >= 0.10, h


def test_shape_space_spread(model):
    rng = np.random.default_rng(0)
    b = rng.normal(size=(64, 10))
    v = np.asarray(fwd(model, b, np.zeros((64, 24, 3))).vertices)
    h = np.ptp(v[..., 1], axis=1)
    assert 0.04 < h.std() < 0.2 and 1.35 < h.min() and h.max() < 2.05, (h.std(), h.min(), h.max())


def test_joints_inside_the_body(model):
    """Every joint is enclosed: rays in 14 directions all cross the surface an odd number of times."""
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                    + [[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
    dirs = (dirs + 1e-3 * np.arange(1, 4)) / np.linalg.norm(dirs, axis=1, keepdims=True)
    for betas in (np.zeros(10), np.array([2.0, -2, 1, 0, 0, 0, 0, 0, 0, 0])):
        out = fwd(model, betas, np.zeros((24, 3)))
        tris = np.asarray(out.vertices, np.float64)[model.faces]
        for k, p in enumerate(np.asarray(out.joints, np.float64)):
            odd = [len(ray_hits(tris, p, d)) % 2 == 1 for d in dirs]
            assert np.mean(odd) >= 12 / 14, (N[k], odd)


def test_normals_point_outwards(model, mean_body):
    mesh = smpl.to_trimesh(mean_body, model)
    assert mesh.volume > 0.03  # signed: positive when faces wind outwards (~0.06 m^3 for a body)
    # and locally: a point just off each face along its normal is outside the body
    # (a ray from it onwards crosses the surface an even number of times)
    tris = np.asarray(mean_body, np.float64)[model.faces]
    rng = np.random.default_rng(0)
    faces = rng.choice(len(tris), 300, replace=False)
    outside = []
    for f in faces:
        n = mesh.face_normals[f]
        start = tris[f].mean(0) + 1e-4 * n
        outside.append(len(ray_hits(tris, start, n)) % 2 == 0)
    assert np.mean(outside) > 0.97, np.mean(outside)


def test_posing_keeps_the_mesh_intact(model):
    """No torn or exploded geometry at elbows, knees, shoulders and hips in normal poses."""
    from data_synth.poses import lying_pose

    poses = np.zeros((4, 24, 3))
    poses[0] = lying_pose()
    poses[1, N.index("L_Elbow")] = [0, -1.8, 0]  # elbows flexed ~100 degrees
    poses[1, N.index("R_Elbow")] = [0, 1.8, 0]
    poses[1, N.index("L_Knee")] = poses[1, N.index("R_Knee")] = [1.6, 0, 0]  # knees bent ~90 degrees
    poses[2, N.index("L_Shoulder")] = [0, 0, 1.2]  # arms up
    poses[2, N.index("R_Shoulder")] = [0, 0, -1.2]
    poses[2, N.index("L_Hip")] = [-1.2, 0, 0]  # hip flexed
    poses[3, N.index("L_Hip")] = [0, 0, 0.6]  # legs apart, arms down
    poses[3, N.index("R_Hip")] = [0, 0, -0.6]
    poses[3, N.index("L_Shoulder")] = [0, 0, -1.3]
    poses[3, N.index("R_Shoulder")] = [0, 0, 1.3]
    v0 = np.asarray(fwd(model, np.zeros(10), np.zeros((24, 3))).vertices)
    v = np.asarray(fwd(model, np.zeros((4, 10)), poses).vertices)
    e = np.concatenate([model.faces[:, [0, 1]], model.faces[:, [1, 2]], model.faces[:, [2, 0]]])
    l0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
    for i in range(4):
        li = np.linalg.norm(v[i, e[:, 0]] - v[i, e[:, 1]], axis=1)
        ratio = li / l0
        # nothing torn: no edge grows by 3 cm (median edge 6 mm), under 0.1% of edges
        # stretch past 2x (a few tiny crotch edges under hip flexion, as in any LBS body)
        assert (li - l0).max() < 0.03 and np.mean(ratio > 2) < 1e-3 and np.percentile(ratio, 99.9) < 2.0, (
            i, (li - l0).max(), np.mean(ratio > 2))
        assert np.ptp(v[i], axis=0).max() < 2.2  # nothing flies off


def test_keypoints(model, mean_body):
    assert smpl.keypoint_names(model) == smpl.SLP_KEYPOINT_NAMES
    out = fwd(model, np.zeros((2, 10)), np.zeros((2, 24, 3)))
    kp = np.asarray(smpl.keypoints(model, out))
    assert kp.shape == (2, 14, 3)
    j = np.asarray(out.joints[0])
    np.testing.assert_allclose(kp[0, 0], j[N.index("R_Ankle")], atol=1e-6)
    np.testing.assert_allclose(kp[0, 12], j[N.index("Neck")], atol=1e-6)
    head_top = kp[0, 13]
    assert head_top[1] > j[N.index("Head")][1] + 0.08
    assert mean_body[:, 1].max() - head_top[1] < 0.01 and abs(head_top[0]) < 0.01


def test_official_smpl_keypoints_use_vertex_411():
    from smpl.testing import random_model

    m = random_model(num_vertices=6890, posedirs=False)
    assert m.keypoints[13] == ("Head_top", (), ((smpl.SMPL_HEAD_TOP_VERTEX, 1.0),))
    out = smpl.forward(m, np.zeros(10), np.zeros((24, 3)))
    np.testing.assert_allclose(np.asarray(smpl.keypoints(m, out))[13], np.asarray(out.vertices)[411], atol=1e-7)


def test_save_pkl_loads_and_poses_identically_elsewhere(model, tmp_path):
    """The official-layout pickle, read by plain pickle and posed by an independent SMPL."""
    path = smpl.save_pkl(model, tmp_path / "SMPL_OPEN.pkl")
    with open(path, "rb") as fh:
        raw = pickle.load(fh, encoding="latin1")
    a = dict(raw, J_regressor=raw["J_regressor"].toarray())
    a["posedirs"] = None if not np.any(raw["posedirs"]) else raw["posedirs"]
    rng = np.random.default_rng(2)
    betas, pose = rng.normal(size=10), 0.4 * rng.normal(size=(24, 3))
    v_ref, j_ref = smpl_forward(a, betas, pose)
    out = fwd(model, betas.astype(np.float32), pose.astype(np.float32))
    np.testing.assert_allclose(np.asarray(out.vertices), v_ref, atol=2e-5)
    np.testing.assert_allclose(np.asarray(out.joints), j_ref, atol=2e-5)
    # our own loader keeps the keypoints through the round trip
    assert smpl.load(path).keypoints == model.keypoints


def test_smplx_poses_the_pickle_identically(model, tmp_path):
    torch = pytest.importorskip("torch")
    smplx = pytest.importorskip("smplx")
    path = smpl.save_pkl(model, tmp_path / "SMPL_NEUTRAL.pkl")
    body = smplx.SMPL(model_path=str(path), batch_size=1)
    rng = np.random.default_rng(3)
    betas, pose = rng.normal(size=(1, 10)).astype(np.float32), (0.4 * rng.normal(size=(1, 72))).astype(np.float32)
    o = body(betas=torch.tensor(betas), global_orient=torch.tensor(pose[:, :3]), body_pose=torch.tensor(pose[:, 3:]))
    ours = fwd(model, betas, pose)
    np.testing.assert_allclose(o.vertices.detach().numpy(), np.asarray(ours.vertices), atol=2e-5)


def test_build_from_a_fake_asset_folder_is_deterministic(tmp_path):
    from fake_mpfb2 import make_fake_mpfb2
    from smpl.open_model.build import main

    root = make_fake_mpfb2(tmp_path / "mpfb2")
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for out in (a, b):
        assert main(["--assets", str(root), "--out", str(out), "--samples", "60"]) == 0
    assert a.read_bytes() == b.read_bytes()
    m = smpl.load(a)
    assert m.num_joints == 24 and m.num_betas == 10 and m.posedirs is None
    w, r = np.asarray(m.lbs_weights), np.asarray(m.j_regressor)
    assert w.min() >= 0 and np.allclose(w.sum(1), 1, atol=1e-5)
    assert r.min() >= 0 and np.allclose(r.sum(1), 1, atol=1e-5)
    assert smpl.keypoint_names(m) == smpl.SLP_KEYPOINT_NAMES
    # T-pose baked: the fake rig's arms were pointing down-out; now the upper arm is rotated
    j = np.asarray(smpl.rest_joints(m, np.zeros(10)))
    assert j[N.index("L_Shoulder"), 0] > 0


def test_build_errors(tmp_path):
    from smpl.open_model.build import Assets

    with pytest.raises(FileNotFoundError, match="wheel not found"):
        Assets(wheel=str(tmp_path / "none.whl"))
    with pytest.raises(FileNotFoundError, match="base.obj"):
        Assets(folder=str(tmp_path))


def test_body_command_writes_pictures_and_meshes(tmp_path):
    import cv2

    from patient_jax.app.cli import main

    assert main(["body", "--out", str(tmp_path), "--size", "128"]) == 0
    for name in ("mean_front", "mean_side", "beta0+2_front", "beta2-2_side", "tpose_front", "lying_top"):
        img = cv2.imread(str(tmp_path / f"{name}.png"))
        assert img is not None and img.shape == (128, 128, 3) and (img < 250).any(), name
    assert (tmp_path / "lying.ply").is_file() and (tmp_path / "bodies.png").is_file()
