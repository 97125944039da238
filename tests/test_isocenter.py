"""`patient_jax.isocenter`: the table's calibration, body parts, thickness and centre, errors.

The empty-table frame is ray-cast here in numpy (an independent construction, not the
renderer): a mattress top (0.9 x 1.95 m) 2.1 m below a tilted camera, the floor 0.75 m under
it, SLP's intrinsics, the sensor's z^2 noise, millimetre steps and dropouts."""

import types

import numpy as np
import pytest

import smpl
from patient_jax import isocenter as I
from smpl.rotations import axis_angle_to_matrix

K = np.array([[367.8, 0, 208.1], [0, 367.8, 259.7], [0, 0, 1]])
H, W = 512, 424


def _empty_table(tilt, shift, height=2.1, seed=0):
    """-> depth [H, W] metres, and the table -> camera (R, t)."""
    r_down = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    R = np.asarray(axis_angle_to_matrix(np.asarray(tilt, np.float32)), np.float64) @ r_down
    centre = np.array([shift[0], height, shift[1]])
    t = -R @ centre
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R  # table frame
    o = centre

    def hit(y):
        s = (y - o[1]) / rays[..., 1]  # the ray's camera depth at the plane y
        p = o + rays * s[..., None]
        return s, p

    s_top, p_top = hit(0.0)
    on = (np.abs(p_top[..., 0]) <= 0.45) & (np.abs(p_top[..., 2]) <= 0.975)
    s_floor, _ = hit(-0.75)
    z = np.where(on, s_top, s_floor)
    rng = np.random.default_rng(seed)
    z = z + rng.normal(size=z.shape) * 0.0005 * z**2
    z = np.round(z * 1000) / 1000
    z[rng.uniform(size=z.shape) < 0.01] = 0.0
    return z, R, t


@pytest.mark.parametrize("tilt,shift", [((0.0, 0.0, 0.0), (0.0, 0.0)), ((0.035, -0.03, 0.02), (0.05, -0.04))])
def test_table_plane_recovers_an_empty_table(tilt, shift):
    depth, R, t = _empty_table(tilt, shift)
    tab = I.table_plane(depth, K)
    true = I.table_from_extrinsics(R, t)
    angle = np.degrees(np.arccos(np.clip(np.dot(tab.normal, true.normal), -1, 1)))
    assert angle < 0.5
    # the plane where the patient lies (the table's centre, and a corner of the mattress)
    for p_table in ([0, 0, 0], [0.4, 0, 0.9]):
        p_cam = R @ np.array(p_table, float) + t
        assert abs(float(tab.height(p_cam))) < 0.002
    # the frame: y up, the long axis along the table (feet towards the image's bottom)
    np.testing.assert_allclose(tab.R @ tab.R.T, np.eye(3), atol=1e-5)
    assert np.dot(tab.R[2], true.R[2]) > np.cos(np.radians(2))
    assert np.linalg.norm(tab.to_table(R @ np.zeros(3) + t)) < 0.02  # the origin: the mattress centre
    assert 0.2 < tab.inlier_fraction < 0.6 and tab.rms < 0.004


def test_table_plane_errors(tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="no plane facing the camera"):
        I.table_plane(rng.uniform(1.0, 3.0, (H, W)), K)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        I.table_plane(np.ones((4, H, W)), K)
    with pytest.raises(ValueError, match="floating metres"):
        I.table_plane(np.ones((H, W), np.uint16), K)
    with pytest.raises(ValueError, match="finite metres"):
        I.table_plane(np.full((H, W), -1.0), K)
    with pytest.raises(ValueError, match="intrinsics"):
        I.table_plane(np.ones((H, W)), np.eye(2))
    with pytest.raises(ValueError, match="almost no depth"):
        I.table_plane(np.zeros((H, W)), K)
    # calibration files: round trip, missing, corrupt, not rigid
    depth, R, t = _empty_table((0.02, 0.0, 0.0), (0.0, 0.0))
    tab = I.table_plane(depth, K)
    back = I.load_calibration(I.save_calibration(tab, tmp_path / "cal.json"))
    np.testing.assert_allclose(back.R, tab.R, atol=1e-6)
    assert back.offset == pytest.approx(tab.offset)
    with pytest.raises(FileNotFoundError, match="calibration file not found"):
        I.load_calibration(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a table calibration"):
        I.load_calibration(tmp_path / "bad.json")
    d = tab.to_dict()
    d["R"] = (2 * np.eye(3)).tolist()
    (tmp_path / "skew.json").write_text(__import__("json").dumps(d))
    with pytest.raises(ValueError, match="rigid"):
        I.load_calibration(tmp_path / "skew.json")


def _cylinder(radius, length, rings=41, sections=32):
    """A closed-ring tube along z, resting on y = 0: vertices [rings * sections, 3]."""
    a = np.arange(sections) * 2 * np.pi / sections  # includes the top (pi / 2 when sections % 4 == 0)
    z = np.linspace(-length / 2, length / 2, rings)
    ring = np.stack([radius * np.cos(a), radius + radius * np.sin(a)], -1)
    v = np.concatenate([np.column_stack([ring, np.full(sections, zz)]) for zz in z])
    faces = []
    for r in range(rings - 1):
        for s in range(sections):
            p, q = r * sections + s, r * sections + (s + 1) % sections
            faces += [[p, q, p + sections], [q, q + sections, p + sections]]
    return v, np.array(faces)


def test_part_thickness_of_a_known_mesh_is_exact():
    import trimesh

    names = smpl.SMPL_JOINT_NAMES
    v, faces = _cylinder(0.12, 1.0)
    w = np.zeros((len(v), len(names)), np.float32)
    w[:, names.index("Spine1")] = 1.0  # all trunk
    model = types.SimpleNamespace(lbs_weights=w, joint_names=names)
    # the table: tilted and shifted in the camera; the mesh placed on it through the true transform
    R = np.asarray(axis_angle_to_matrix(np.array([0.03, -0.02, 0.01], np.float32)), np.float64) @ np.array(
        [[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    t = -R @ np.array([0.02, 2.1, -0.03])
    table = I.table_from_extrinsics(R, t)
    joints = np.zeros((24, 3))
    joints[names.index("Pelvis"), 2] = 0.2  # the abdomen's slab: from the pelvis (z = 0.2) to Spine2 (z = -0.2)
    joints[names.index("Spine2"), 2] = -0.2
    cam = lambda x: x @ R.T + t  # noqa: E731
    res = I.measure(model, cam(v), cam(joints), table, "abdomen", isocenter_height=0.2)
    # trimesh's reference: the tube's cross-sections across the slab, their highest point
    mesh = trimesh.Trimesh(v, faces, process=False)
    top = max(trimesh.intersections.mesh_plane(mesh, [0, 0, 1], [0, 0, z])[..., 1].max()
              for z in np.linspace(-0.19, 0.19, 7))
    assert top == pytest.approx(0.24, abs=1e-9)
    assert float(res.thickness) == pytest.approx(top, abs=1e-5)
    assert float(res.centre_height) == pytest.approx(0.12, abs=1e-5)
    assert float(res.table_move) == pytest.approx(0.2 - 0.12, abs=1e-5)
    np.testing.assert_allclose(res.extent, [-0.2, 0.2], atol=1e-5)  # along the table, head end first
    np.testing.assert_allclose(res.centre, [0.0, 0.12, 0.0], atol=1e-5)
    assert 15 * 32 <= int(res.vertices) <= 17 * 32  # the rings in the slab (its two end rings lie on its bounds)
    # no vertex of the part: zero, not a crash
    w0 = np.zeros_like(w)
    empty = I.measure(types.SimpleNamespace(lbs_weights=w0, joint_names=names), cam(v), cam(joints), table, "head")
    assert int(empty.vertices) == 0 and float(empty.thickness) == 0.0


def test_parts_of_the_open_body_lie_in_order_and_isocenter_errors():
    body = smpl.load("open")
    pose = np.zeros((24, 3), np.float32)
    pose[0] = [-np.pi / 2, 0, 0]  # supine in the table frame, head towards -z
    o = smpl.forward(body, np.zeros(10), pose)
    v = np.asarray(o.vertices)
    shift = np.array([0, -v[:, 1].min(), 0])
    table = I.table_from_extrinsics(np.eye(3), np.zeros(3))  # camera frame = table frame
    mids = {}
    for part in ("pelvis", "abdomen", "thorax", "head"):
        mask, vt = I.part_vertices(body, v + shift, np.asarray(o.joints) + shift, table, part)
        assert int(mask.sum()) > 50, part
        mids[part] = float(np.median(np.asarray(vt)[np.asarray(mask), 2]))
    assert mids["pelvis"] > mids["abdomen"] > mids["thorax"] > mids["head"]  # feet -> head is +z -> -z
    r = I.measure(body, v + shift, np.asarray(o.joints) + shift, table, "head")
    assert 0.15 < float(r.thickness) < 0.3  # a head lying on its back
    from patient_jax.infer.types import Prediction

    with pytest.raises(ValueError, match="unknown body part"):
        I.measure(body, v, np.asarray(o.joints), table, "knee")
    with pytest.raises(ValueError, match="Prediction"):
        I.isocenter(body, {"vertices": v}, table, "head")
    fake = Prediction(*([np.zeros(1)] * 10), vertices=v[:10], joints3d=np.asarray(o.joints), keypoints3d=np.zeros(1))
    with pytest.raises(ValueError, match="does not fit the body"):
        I.isocenter(body, fake, table, "head")
    with pytest.raises(ValueError, match="TablePlane"):
        I.isocenter(body, fake, "table", "head")
    img = I.side_view(body, v + shift, np.asarray(o.joints) + shift, table, r)
    assert img.shape == (360, 900, 3) and img.dtype == np.uint8 and (img < 250).any()
    # the vertices held at the table: drawn in magenta; refine's -1 (no table term weighing) is not drawn
    low = np.argsort((v + shift)[:, 1])[:4]
    from patient_jax.clinical.isocentering import CONTACT_COLOUR

    magenta = lambda im: int(np.all(im == np.array(CONTACT_COLOUR, np.uint8), -1).sum())
    held = I.side_view(body, v + shift, np.asarray(o.joints) + shift, table, r, contact=low)
    assert magenta(img) == 0 and magenta(held) > 20
    none = I.side_view(body, v + shift, np.asarray(o.joints) + shift, table, r, contact=np.full(4, -1))
    np.testing.assert_array_equal(none, img)
    some = I.side_view(body, v + shift, np.asarray(o.joints) + shift, table, r, contact=np.r_[low[:2], -1, -1])
    assert 0 < magenta(some) <= magenta(held)
    with pytest.raises(ValueError, match="vertex indices below"):
        I.side_view(body, v + shift, np.asarray(o.joints) + shift, table, r, contact=np.array([len(v)]))


def test_refine_weights_are_swept_on_validation_subjects_only(tmp_path):
    from patient_jax.clinical.refine_tuning import run_refine_sweep

    for bad in ([91], [81, 100], [30], []):
        with pytest.raises(ValueError, match="validation subjects"):
            run_refine_sweep(tmp_path, {"w_pose": [0.05]}, subjects=bad)
    with pytest.raises(ValueError, match="not RefineConfig fields"):
        run_refine_sweep(tmp_path, {"w_nothing": [1.0]})
    with pytest.raises(ValueError, match="not RefineConfig fields"):
        run_refine_sweep(tmp_path, {})
    assert not (tmp_path / "slp").exists()  # refused before rendering anything


def test_plane_coef_inverts_plane_in_camera():
    from patient_jax.geometry.table import plane_coef, plane_in_camera

    K = np.array([[367.8, 0, 208.1], [0, 367.8, 259.7], [0, 0, 1]], np.float32)
    n = np.array([0.05, -0.3, -0.95], np.float32)
    n /= np.linalg.norm(n)
    coef = np.asarray(plane_coef(n, 2.1, K, (512, 424)))
    # by hand: a pixel's ray meets the plane (n . P + 2.1 = 0) at 1 / Z = -(n . K^-1 [u, v, 1]) / 2.1
    for u, v in ((0.0, 0.0), (300.0, 100.0), (423.0, 511.0)):
        inv_z = -(n @ np.linalg.inv(K) @ np.array([u, v, 1.0])) / 2.1
        assert coef[0] * u / 424 + coef[1] * v / 512 + coef[2] == pytest.approx(inv_z, rel=1e-5)
    n2, o2 = plane_in_camera(coef, K, (512, 424))
    np.testing.assert_allclose(n2, n, atol=1e-5)
    assert float(o2) == pytest.approx(2.1, rel=1e-5)


def test_the_lowest_vertex_above_the_table_by_hand():
    from patient_jax.clinical.refine_tuning import lowest_vertex
    from patient_jax.geometry.table import table_from_extrinsics

    # a camera 2 m above the table, looking straight down: a point's height is 2 - z
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float32)
    tab = table_from_extrinsics(R, -R @ np.array([0, 2.0, 0], np.float32))
    v = np.array([[[0.1, 0.0, 1.7], [0.0, 0.2, 1.95], [0.0, 0.0, 1.8]],
                  [[0.0, 0.0, 2.03], [0.3, 0.1, 1.6], [0.0, 0.0, 1.9]]], np.float32)
    np.testing.assert_allclose(lowest_vertex(v, [tab, tab]), [0.05, -0.03], atol=1e-6)
    np.testing.assert_allclose(lowest_vertex(v, [tab, tab], np.array([False, True, True])), [0.05, 0.1], atol=1e-6)
    with pytest.raises(ValueError, match=r"\[N, V, 3\]"):
        lowest_vertex(v[0], [tab])
    with pytest.raises(ValueError, match="mask"):
        lowest_vertex(v, [tab, tab], np.zeros(3, bool))
