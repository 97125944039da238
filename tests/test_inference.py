"""predict's parts against hand-made frames and OpenCV; its input checks; bundles' errors.

The whole `predict` with trained weights is tested in test_pretrained.py (the shipped
weights) and test_experiments_keypoints.py (a bundle of smoke runs, the CLI)."""

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_synth.slp_layout import DEPTH_K
from patient_jax import infer as I
from patient_jax.geometry.camera import crop_frames, keypoint_box
from patient_jax.infer import pipeline

H, W = 512, 424
K = DEPTH_K


def scene(patient=True, tilt=0.0):
    """A hand-made depth frame: floor at 2.85 m; a mattress (x 120-300, y 60-460) on the plane
    z = 2.1 + tilt * (x - 212) / 424; a 0.15 m high box patient at x 180-240, y 100-400."""
    y, x = np.mgrid[:H, :W].astype(np.float32)
    d = np.full((H, W), 2.85, np.float32)
    bed = (x >= 120) & (x <= 300) & (y >= 60) & (y <= 460)
    d[bed] = (2.1 + tilt * (x - 212) / 424)[bed]
    if patient:
        body = (x >= 180) & (x <= 240) & (y >= 100) & (y <= 400)
        d[body] -= 0.15
    d[::37, ::41] = 0.0  # missing pixels
    return d


@pytest.mark.parametrize("tilt", [0.0, 0.05])
def test_find_patient_on_a_hand_made_frame(tilt):
    cfg = I.PredictConfig()
    box, presence, height = (np.asarray(a) for a in I.find_patient(scene(tilt=tilt), cfg))
    assert presence == 1.0
    # the mattress sits at height 0, the patient 0.15 m above it (the plane fit in inverse depth is exact)
    assert abs(np.median(height[200:300, 130:170])) < 2e-3
    assert abs(np.median(height[150:350, 190:230]) - 0.15) < 5e-3
    # the box: the patient's x 180-240, y 100-400 (1st-99th percentiles), 1.1 x its 300 px height, centred
    x0, y0, side = box
    cx, cy = x0 + side / 2 - 0.5, y0 + side / 2 - 0.5
    assert abs(cx - 210) < 2 and abs(cy - 250) < 4
    assert abs(side - (1.1 * 300 + 1)) < 10


def test_find_patient_box_centre_on_an_exactly_known_foreground():
    """`find_patient`'s box centre, pinned to 1e-3 px: a flat mattress 2 m away and a block
    0.2 m above it over columns 150-260 and rows 90-381 (inclusive; symmetric, so its 1st-99th
    percentile extent is centred on (205, 235.5)); the box's centre in the crops' convention is
    `x0 + side / 2 - 0.5`."""
    d = np.full((H, W), 2.0, np.float32)
    d[90:382, 150:261] = 1.8
    box, presence, _ = (np.asarray(a) for a in I.find_patient(d, I.PredictConfig()))
    x0, y0, side = box
    assert presence == 1.0
    assert abs(x0 + side / 2 - 0.5 - 205.0) < 1e-3 and abs(y0 + side / 2 - 0.5 - 235.5) < 1e-3


def test_find_patient_box_matches_a_sort_of_the_foregrounds_coordinates():
    """The box from its definition in numpy: an irregular foreground (three overlapping
    ellipses and scattered specks 0.2 m above a flat mattress) whose 1st-99th percentile
    extent is read off `np.sort` of the foreground pixels' coordinates, as the docstring says."""
    rng = np.random.default_rng(5)
    y, x = np.mgrid[:H, :W].astype(np.float32)
    fg = np.zeros((H, W), bool)
    for cx, cy, ax, ay in ((190, 150, 40, 60), (230, 280, 55, 90), (170, 400, 30, 45)):
        fg |= ((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2 <= 1
    fg |= rng.random((H, W)) < 0.002  # specks: the percentiles must skip them
    d = np.where(fg, 1.8, 2.0).astype(np.float32)
    cfg = I.PredictConfig()
    box, _, height = (np.asarray(a) for a in I.find_patient(d, cfg))
    got_fg = (height > cfg.fg_height) & (height < 1.0)
    np.testing.assert_array_equal(got_fg, fg)  # the plane is exact here: the foreground is the drawn one
    n = int(fg.sum())
    ys, xs = np.nonzero(fg)
    lo = lambda c: np.sort(c)[n // 100]  # noqa: E731
    hi = lambda c: np.sort(c)[n - 1 - n // 100]  # noqa: E731
    cx, cy = (lo(xs) + hi(xs)) / 2, (lo(ys) + hi(ys)) / 2
    side = max(cfg.fg_box_scale * max(hi(xs) - lo(xs), hi(ys) - lo(ys)) + 1.0, 32.0)
    np.testing.assert_allclose(box, [cx + 0.5 - side / 2, cy + 0.5 - side / 2, side], atol=1e-3)


def test_find_patient_on_an_empty_table():
    cfg = I.PredictConfig()
    box, presence, height = (np.asarray(a) for a in I.find_patient(scene(patient=False), cfg))
    assert presence < 0.05
    assert np.abs(np.median(height[100:400, 130:290])) < 2e-3
    # nobody there: the box falls back to the whole frame, centred
    assert box[2] == max(H, W)


def test_crop_frames_matches_opencv():
    rng = np.random.default_rng(0)
    img = rng.random((H, W, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 3)  # smooth: OpenCV interpolates in 1/32 px steps
    depth = rng.random((H, W)).astype(np.float32)
    box = np.array([37.3, 61.8, 301.7], np.float32)
    S = 96
    s = S / box[2]
    A = np.array([[s, 0, -box[0] * s - 0.5], [0, s, -box[1] * s - 0.5]])
    want = cv2.warpAffine(img, A, (S, S), flags=cv2.INTER_LINEAR)
    got = np.asarray(crop_frames(img, box, S, 1))
    np.testing.assert_allclose(got[1:-1, 1:-1], want[1:-1, 1:-1], atol=2e-3)
    want_d = cv2.warpAffine(depth, A, (S, S), flags=cv2.INTER_NEAREST)
    got_d = np.asarray(crop_frames(depth[..., None], box, S, 0))[..., 0]
    assert np.mean(got_d == want_d) > 0.99
    # outside the frame: zeros
    far = np.asarray(crop_frames(img, np.array([-500.0, -500.0, 100.0]), 8, 1))
    assert np.all(far == 0)


def test_keypoint_box_is_the_crops_box():
    from patient_jax.datasets import crop_example

    kp = np.array([[100.0, 50.0], [180.0, 400.0], [150.0, 200.0]], np.float32)
    want = crop_example({"joints": kp, "visible": np.ones(3), "subject": 1, "frame": 1, "cover": "uncover"},
                        64)["box"]
    np.testing.assert_allclose(np.asarray(keypoint_box(kp, 1.2)), want, rtol=1e-6)


@pytest.fixture(scope="module")
def tiny():
    cfg = I.PredictConfig(input_size=32, rgb_arch="micro", depth_arch="micro", fusion_dim=16, fusion_heads=2,
                          fusion_grid=4, fusion_hidden=16, regressor_arch="tiny", regressor_heatmap_size=32,
                          regressor_sigma=1.0, passes=1)  # one pass: a smaller graph to compile
    from smpl.testing import random_model

    return I.init_params(jax.random.PRNGKey(0), cfg, random_model())


def frame(patient=True):
    d = scene(patient)
    rgb = np.full((H, W, 3), 0.5, np.float32)
    return np.concatenate([rgb, d[..., None]], -1)


def test_predict_rejects_bad_input(tiny):
    f = frame()
    bad = [
        (f[..., 0], "expected rgbd \\[H, W, 4\\]"),
        (f[None, None], "expected rgbd"),
        (f[..., :3], "expected 4 channels"),
    ]
    for x, msg in bad:
        with pytest.raises(ValueError, match=msg):
            I.predict(tiny, x)
    nan = f.copy()
    nan[10, 10, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        I.predict(tiny, nan)
    neg = f.copy()
    neg[10, 10, 3] = -1
    with pytest.raises(ValueError, match="metres >= 0"):
        I.predict(tiny, neg)
    empty = f.copy()
    empty[..., 3] = 0
    with pytest.raises(ValueError, match="all depth is missing"):
        I.predict(tiny, np.stack([f, empty]))
    loud = f.copy()
    loud[0, 0, 0] = 300
    with pytest.raises(ValueError, match="RGB must be in"):
        I.predict(tiny, loud)
    with pytest.raises(ValueError, match="intrinsics must be \\[3, 3\\] or \\[B, 3, 3\\]"):
        I.predict(tiny, f, np.eye(2))
    with pytest.raises(ValueError, match="with B = 2"):
        I.predict(tiny, np.stack([f, f]), np.stack([K, K, K]))
    with pytest.raises(ValueError, match="positive focal"):
        I.predict(tiny, f, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="at least 32 x 32"):
        I.predict(tiny, f[:16, :16])
    with pytest.raises(ValueError, match="PredictParams"):
        I.predict({"rgb": {}}, f)
    with pytest.raises(ValueError, match="uint8"):
        I.predict(tiny, f.astype(np.uint8))


def test_predict_batch_agrees_with_single_frames_and_compiles_once(tiny):
    a, b = frame(), frame(patient=False)
    b[..., :3] = 0.3
    n0 = pipeline.TRACES["predict"]
    one = I.predict(tiny, a)
    I.predict(tiny, a * np.array([1, 1, 1, 1], np.float32))  # a second call of the same shape: no retrace
    assert pipeline.TRACES["predict"] == n0 + 1
    both = I.predict(tiny, np.stack([a, b]), np.stack([K, K]))
    assert pipeline.TRACES["predict"] == n0 + 2
    for name in ("keypoints", "score", "vertices", "transl", "box", "confidence"):
        np.testing.assert_allclose(np.asarray(getattr(both, name))[0], np.asarray(getattr(one, name)), rtol=1e-4,
                                   atol=1e-4, err_msg=name)
    # uint8-valued RGB is scaled: the same frame given as 0-255 floats predicts the same
    c = a.copy()
    c[..., :3] = np.round(c[..., :3] * 255)
    np.testing.assert_allclose(np.asarray(I.predict(tiny, c).keypoints), np.asarray(I.predict(tiny, c / np.array(
        [255, 255, 255, 1], np.float32)).keypoints), atol=1e-3)
    # the empty table: no crash, finite outputs, (almost) no confidence
    assert np.all(np.isfinite(np.asarray(both.vertices)))
    assert float(both.presence[1]) < 0.05 and float(np.max(both.confidence[1])) < 0.05
    assert float(both.presence[0]) == 1.0
    # shapes of the documented fields
    V = tiny.body.num_vertices
    assert both.keypoints.shape == (2, 14, 2) and both.vertices.shape == (2, V, 3)
    assert both.joints3d.shape == (2, 24, 3) and both.keypoints3d.shape == (2, 14, 3)
    assert both.pose.shape == (2, 24, 3) and both.betas.shape == (2, 10) and both.score.shape == (2,)
    # smplx semantics of transl: forward(body, betas, pose, transl) gives the vertices
    import smpl

    o = smpl.forward(tiny.body, np.asarray(one.betas), np.asarray(one.pose), np.asarray(one.transl))
    np.testing.assert_allclose(np.asarray(o.vertices), np.asarray(one.vertices), atol=2e-4)


def test_predict_stages_one_at_a_time_compute_what_predict_computes(tiny):
    """The profiler's steps (bench_predict --profile) are predict's, split: the same keypoints,
    score, mesh placement and root-relative vertices from the same frames."""
    x = np.stack([frame(), frame()])
    x[1, ..., :3] = 0.3
    want = I.predict(tiny, x, np.stack([K, K]))
    st = {"rgbd": jax.numpy.asarray(x), "K": jax.numpy.asarray(np.stack([K, K]), jax.numpy.float32)}
    names = []
    for name, fn in pipeline.predict_stages(tiny):
        st.update(fn(st))
        names.append(name)
    with pytest.raises(ValueError, match="PredictParams"):
        pipeline.predict_stages(tiny.config)
    assert names == ["finder", "crops", "rgb detector", "depth detector", "fusion", "decoding", "regressor", "SMPL",
                     "placement"]
    for got, ref in ((st["keypoints"], want.keypoints), (st["score"], want.score), (st["box"], want.box),
                     (st["transl"][:, None] + st["verts"], want.vertices)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-4)


def test_predict_with_its_own_table_fit_as_a_calibration_is_unchanged(tiny):
    from patient_jax.geometry.table import TablePlane, mattress_plane, plane_in_camera

    f = frame()
    cfg = tiny.config
    n, off = plane_in_camera(mattress_plane(f[..., 3], cfg.plane_stride, cfg.plane_below), K, (H, W))
    tab = TablePlane(normal=np.asarray(n), offset=float(off), R=np.eye(3), t=np.zeros(3))
    a, b = I.predict(tiny, f), I.predict(tiny, f, table=tab)
    np.testing.assert_allclose(b.box, a.box, atol=1e-2)
    np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-2)
    # a table 30 cm higher (the patient "under" it) leaves nobody on it
    high = TablePlane(normal=np.asarray(n), offset=float(off) - 0.3, R=np.eye(3), t=np.zeros(3))
    assert float(I.predict(tiny, f, table=high).presence) < float(a.presence)
    with pytest.raises(ValueError, match="TablePlane"):
        I.predict(tiny, f, table=(n, off))
    with pytest.raises(ValueError, match="2 tables for 1 frame"):
        I.predict(tiny, f, table=[tab, tab])
    with pytest.raises(ValueError, match="finite"):
        I.predict(tiny, f, table=TablePlane(normal=np.asarray(n), offset=float("nan"), R=np.eye(3), t=np.zeros(3)))

def test_bundle_round_trip_and_errors(tiny, tmp_path):
    p = I.save_bundle(tiny, tmp_path / "b.npz", meta={"what": "test"})
    back = I.load_bundle(p, tiny.body)
    assert back.config == tiny.config
    a = jax.tree.leaves(tiny.rgb)
    b = jax.tree.leaves(back.rgb)
    assert len(a) == len(b)
    # float16 storage: within float16's precision
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=2e-3, atol=1e-4)
    with pytest.raises(FileNotFoundError, match="bundle not found"):
        I.load_bundle(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read bundle"):
        I.load_bundle(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a patient-jax bundle"):
        I.load_bundle(tmp_path / "other.npz")
    # a missing and a misshapen entry
    with np.load(p, allow_pickle=False) as z:
        flat = {k: z[k] for k in z.files}
    key = next(k for k in flat if k.startswith("rgb/params/head"))
    cut = {k: v for k, v in flat.items() if k != key}
    np.savez(tmp_path / "cut.npz", **cut)
    with pytest.raises(ValueError, match="missing"):
        I.load_bundle(tmp_path / "cut.npz", tiny.body)
    flat[key] = np.zeros((1, 2, 3), np.float16)
    np.savez(tmp_path / "shape.npz", **flat)
    with pytest.raises(ValueError, match="has shape"):
        I.load_bundle(tmp_path / "shape.npz", tiny.body)
    cfg = json.loads(str(flat["__config__"]))
    cfg["passes"] = 5
    flat["__config__"] = np.array(json.dumps(cfg))
    np.savez(tmp_path / "cfg.npz", **flat)
    with pytest.raises(ValueError, match="passes must be 1 or 2"):
        I.load_bundle(tmp_path / "cfg.npz", tiny.body)
    with pytest.raises(FileNotFoundError, match="synthetic-small"):
        I.load_pretrained("no-such-weights")


def test_a_bundle_part_as_a_training_init(tiny, tmp_path):
    """`train.weights.load_init(bundle, part)`: one network of a bundle, to fine-tune from (the
    shipped v2 detectors start from v1's); the whole bundle without a part is refused."""
    from patient_jax.infer.bundles import is_bundle
    from patient_jax.train.weights import load_init

    p = I.save_bundle(tiny, tmp_path / "b.npz")
    back = I.load_bundle(p, tiny.body)
    got = load_init(p, "depth")
    flat = lambda t: {"/".join(str(k.key) for k in path): np.asarray(v)  # noqa: E731
                      for path, v in jax.tree_util.tree_flatten_with_path(t)[0]}
    want, have = flat(back.depth), flat(got)
    assert want and set(have) == set(want)
    for k in want:
        np.testing.assert_array_equal(have[k], want[k])
    with pytest.raises(ValueError, match="say which one"):
        load_init(p)
    np.savez(tmp_path / "plain.npz", **{"params/a/kernel": np.zeros(2)})
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert is_bundle(p) and is_bundle("synthetic-small-v1")
    assert not is_bundle(tmp_path / "plain.npz") and not is_bundle(tmp_path / "junk.npz")
    assert not is_bundle(tmp_path / "missing.npz")
    assert set(load_init(tmp_path / "plain.npz")["params"]["a"]) == {"kernel"}  # a plain file reads as before


def test_rebundle_sets_predict_settings_and_refuses_bad_ones(tiny, tmp_path):
    """`infer.runs.rebundle` with settings only: the config changes in those fields, every
    weight stays; a network-shaping field, a non-number, NaN and a fractional count are refused."""

    from patient_jax.infer.runs import rebundle

    base = I.save_bundle(tiny, tmp_path / "b.npz")
    back = I.load_bundle(base, tiny.body)
    out = rebundle(base, tmp_path / "s.npz", settings={"plane_below": 0.4, "passes": 1})
    got = I.load_bundle(out, tiny.body)
    assert got.config == dataclasses.replace(back.config, plane_below=0.4, passes=1)
    for a, b in zip(jax.tree_util.tree_leaves((back.rgb, back.regressor)), jax.tree_util.tree_leaves((got.rgb, got.regressor)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for bad, msg in (({"input_size": 64}, "shape its networks"), ({"plane_below": "x"}, "finite number"),
                     ({"plane_below": float("nan")}, "finite number"), ({"passes": 1.5}, "whole number"),
                     ({"passes": 3}, "1 or 2")):
        with pytest.raises(ValueError, match=msg):
            rebundle(base, tmp_path / "bad.npz", settings=bad)


def test_the_first_shipped_weights_stay_readable():
    """v1 (`synthetic-small-v1`, v2's starting point) is a bundle of the crop-median depth input."""
    v1 = I.load_pretrained("synthetic-small-v1")
    assert v1.config.depth_input == "median"
    assert v1.config.input_size == 96


def test_depth_input_is_the_height_above_the_crops_median_surface():
    """The depth network's input on a hand-made frame: a floor 2 m away with a box raised 0.3 m
    on a third of it and a hole; the box is +1.2 (0.3 m in units of 0.25 m, nearer is higher),
    the floor (the median) 0, the hole 0."""
    from patient_jax.data.inputs import network_depth

    d = np.full((1, 12, 12, 1), 2.0, np.float32)
    d[0, 2:6, 2:11] = 1.7
    d[0, 9, 9] = 0.0
    got = np.asarray(network_depth(d))[0, ..., 0]
    want = np.zeros((12, 12), np.float32)
    want[2:6, 2:11] = (2.0 - 1.7) / 0.25
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_the_mesh_is_placed_along_the_rays_by_the_depth_under_the_torso():
    """`place_mesh` on a hand-made mesh over a flat depth map 2 m away: the torso joints lie
    0.1 m behind the mesh's surface above them, so the joints are at 2.1 m along their rays and
    the translation is the one the keypoints were projected with."""
    from patient_jax.infer.pipeline import place_mesh
    from patient_jax.infer.types import TORSO

    K = np.array([[300.0, 0, 100.0], [0, 300.0, 80.0], [0, 0, 1]], np.float32)
    t_true = np.array([0.12, -0.05, 2.1], np.float32)
    kp3d = np.zeros((14, 3), np.float32)
    kp3d[list(TORSO)] = [[-0.1, 0.3, 0.0], [0.1, 0.3, 0.0], [-0.2, -0.2, 0.0], [0.2, -0.2, 0.0]]
    surface = kp3d[list(TORSO)] + [0, 0, -0.1]  # the body's surface above each joint, towards the camera
    behind = kp3d[list(TORSO)] + [0.03, 0.0, 0.05]  # within 6 cm in x, y but farther: not the surface
    far = np.array([[1.0, 1.0, -0.5]], np.float32)  # nearer the camera, but not over a joint
    verts = np.concatenate([surface, behind, far]).astype(np.float32)
    P = kp3d + t_true
    kp = (P[:, :2] / P[:, 2:]) * 300.0 + [100.0, 80.0]
    depth = np.full((160, 200), 2.0, np.float32)
    t = place_mesh(I.PredictConfig(), jax.numpy.asarray(kp), jax.numpy.asarray(depth), jax.numpy.asarray(K),
                   jax.numpy.asarray(verts), jax.numpy.asarray(kp3d), jax.numpy.array([1.0, 0, 0]),
                   jax.numpy.array([0.0, 0.0, 100.0]))
    np.testing.assert_allclose(np.asarray(t), t_true, atol=1e-4)


def test_variable_shapes_depend_on_the_shape_fields_only(tiny):
    """`variable_shapes` is cached by `SHAPE_FIELDS`: every other field must leave the networks'
    variables alone (checked against a direct `eval_shape` of `init`), and every PredictConfig
    field is on one side or the other (a new field has to be classified here)."""
    from patient_jax.infer.networks import SHAPE_FIELDS, networks, variable_shapes

    settings = {"regressor_sigma", "regressor_padding", "regressor_conf_ref", "crop_padding", "passes", "body_model",
                "fg_height", "fg_box_scale", "fg_min_fraction", "plane_stride", "plane_below", "depth_window"}
    fields = {f.name for f in dataclasses.fields(I.PredictConfig)}
    assert fields == set(SHAPE_FIELDS) | settings and not settings & set(SHAPE_FIELDS)
    cfg = dataclasses.replace(tiny.config, passes=2, regressor_sigma=2.0, plane_below=0.4, depth_window=5)
    got = variable_shapes(cfg)
    rgb, depth, fusion, reg = networks(cfg)
    key, S = jax.random.PRNGKey(0), cfg.input_size
    x = jnp.zeros((1, S, S, 3))
    want_rgb = jax.eval_shape(rgb.init, key, x)
    want_reg = jax.eval_shape(reg.init, key, jnp.zeros((1, cfg.regressor_heatmap_size, cfg.regressor_heatmap_size, 14)))
    for a, b in ((got[0], want_rgb), (got[3], want_reg)):
        assert jax.tree.structure(a) == jax.tree.structure(b)
        assert [(s.shape, s.dtype) for s in jax.tree.leaves(a)] == [(s.shape, s.dtype) for s in jax.tree.leaves(b)]
    # a shape field does change them (the cache is keyed by it)
    wide = variable_shapes(dataclasses.replace(cfg, fusion_dim=32))
    assert [s.shape for s in jax.tree.leaves(wide[2])] != [s.shape for s in jax.tree.leaves(got[2])]
