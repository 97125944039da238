"""Conventions the training pipeline chains together, pinned against independent references:
one pixel convention (crops, pairs, heatmap_to_image), DARK on rotated anisotropic Gaussians,
Python-2 SMPL pickles, SMPL's kinematic tree as a literal, quaternions with w < 0, and the
regressor's camera-frame target."""

import dataclasses
import pickle
import pickletools
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse
from scipy.spatial.transform import Rotation

import data_synth as ds
import smpl
from patient_jax import models as M
from patient_jax.datasets import crop_example
from patient_jax.geometry.camera import input_to_heatmap
from patient_jax.train.losses import camera_frame_targets, fit_weak_perspective, weak_perspective
from smpl import rotations as R

# SMPL's kinematic tree, written out (REFERENCE.md), not taken from the code under test
SMPL_TREE = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


# ----------------------------------------------------------------------------- pixels

def _example(rng, W=424, H=512):
    joints = rng.uniform([120, 100], [300, 420], size=(14, 2)).astype(np.float32)
    return {"joints": joints, "visible": np.ones(14, np.float32), "subject": 1, "frame": 1, "cover": "uncover"}


def test_dataset_crop_round_trip_through_heatmap_to_image(rng):
    for size, hm in ((256, 64), (64, 16)):
        ex = _example(rng)
        c = crop_example(ex, size)
        heat = input_to_heatmap(c["joints"], size, hm)
        back = np.asarray(M.heatmap_to_image(jnp.asarray(heat), jnp.asarray(c["box"]), hm))
        np.testing.assert_allclose(back, ex["joints"], atol=2e-3)


def test_dataset_crop_pixels_follow_the_joints(rng):
    """A smooth blob drawn at a joint (pixel centres at integers) sits at that joint in the crop."""
    ex = _example(rng)
    x, y = ex["joints"][0]
    gy, gx = np.mgrid[0:512, 0:424].astype(np.float64)
    blob = np.exp(-((gx - x) ** 2 + (gy - y) ** 2) / (2 * 9.0 ** 2))
    ex["rgb"] = np.repeat((blob * 250.0)[..., None], 3, -1).astype(np.float32)
    c = crop_example(ex, 256)
    img = c["rgb"][..., 0].astype(np.float64)
    img = np.where(img > 0.05 * img.max(), img, 0.0)
    cy, cx = np.mgrid[0:256, 0:256]
    centroid = np.array([(img * cx).sum(), (img * cy).sum()]) / img.sum()
    np.testing.assert_allclose(centroid, c["joints"][0], atol=0.1)
    # the box edge maps to crop px -0.5: x = x0 + (p + 0.5) * side / size
    x0, y0, side = c["box"]
    np.testing.assert_allclose(c["joints"], (ex["joints"] - [x0, y0]) * 256 / side - 0.5, atol=1e-3)


def test_pair_round_trip_through_heatmap_to_image(small_model_with_keypoints):
    cfg = ds.PairConfig(crop_scale_jitter=0.0, crop_shift_jitter=0.0, heatmaps=False)
    b = jax.device_get(ds.sample_pairs(jax.random.PRNGKey(3), small_model_with_keypoints, cfg, 16))
    # the image projection of the camera-frame keypoints, with the image intrinsics (numpy)
    k3 = b["keypoints3d"].astype(np.float64)
    uv = np.stack([cfg.focal[0] * k3[..., 0] / k3[..., 2] + cfg.principal[0],
                   cfg.focal[1] * k3[..., 1] / k3[..., 2] + cfg.principal[1]], -1)
    back = np.asarray(M.heatmap_to_image(jnp.asarray(b["keypoints2d"]), jnp.asarray(b["box"]), cfg.heatmap_size))
    np.testing.assert_allclose(back, uv, atol=2e-3)
    # with jitter off the box is the padded keypoint box, centred
    lo, hi = uv.min(1), uv.max(1)
    side = cfg.crop_padding * (hi - lo).max(-1)
    np.testing.assert_allclose(b["box"][:, 2], side, rtol=1e-4)
    np.testing.assert_allclose(b["box"][:, :2], (lo + hi) / 2 - side[:, None] / 2, atol=2e-3)


@pytest.fixture(scope="module")
def small_model_with_keypoints():
    from smpl.testing import random_model

    m = random_model(seed=5, num_vertices=400)
    assert m.keypoints
    return m


# ----------------------------------------------------------------------------- DARK

def test_dark_on_rotated_anisotropic_gaussians(rng):
    n = 200
    mu = rng.uniform(12.0, 52.0, size=(n, 2))
    theta = rng.uniform(0, np.pi, n)
    s1, s2 = rng.uniform(1.8, 3.0, n), rng.uniform(0.9, 1.4, n)
    g = np.arange(64.0)
    X, Y = np.meshgrid(g, g)  # X[y, x] = x
    maps = []
    for i in range(n):
        c, s = np.cos(theta[i]), np.sin(theta[i])
        Rm = np.array([[c, -s], [s, c]])
        inv = np.linalg.inv(Rm @ np.diag([s1[i] ** 2, s2[i] ** 2]) @ Rm.T)
        dx, dy = X - mu[i, 0], Y - mu[i, 1]
        q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        maps.append(np.exp(-0.5 * q))
    hm = jnp.asarray(np.stack(maps, -1)[None], jnp.float32)
    xy, _ = M.decode_heatmaps(hm, "dark")
    err = np.linalg.norm(np.asarray(xy[0]) - mu, axis=-1)
    assert err.max() <= 0.05, err.max()
    # the quarter-pixel decoding is much coarser on the same maps: DARK's offsets matter here
    arg, _ = M.decode_heatmaps(hm, "argmax")
    assert np.linalg.norm(np.asarray(arg[0]) - mu, axis=-1).max() > 0.2


# ----------------------------------------------------------------------------- Python-2 pickles

class _Py2Pickler(pickle._Pickler):
    """Writes strings and bytes as Python 2 `str` (SHORT_BINSTRING / BINSTRING), as the official
    SMPL files (pickled by Python 2) hold them."""

    dispatch = pickle._Pickler.dispatch.copy()

    def _py2str(self, obj):
        data = obj.encode("latin1") if isinstance(obj, str) else obj
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[str] = _py2str
    dispatch[bytes] = _py2str


def _py2_pickle(arrays) -> bytes:
    import io

    d = dict(arrays)
    d["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
    d["bs_style"] = "lbs"
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=2).dump(d)
    data = buf.getvalue()
    return data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray").replace(b"builtins", b"__builtin__")


def test_python2_pickles_with_byte_strings_load(small_arrays, tmp_path):
    data = _py2_pickle(small_arrays)
    ops = {op.name for op, _, _ in pickletools.genops(data)}
    assert "SHORT_BINSTRING" in ops and "BINSTRING" in ops  # keys, and the arrays' raw data
    assert not ops & {"BINUNICODE", "SHORT_BINUNICODE", "BINBYTES", "SHORT_BINBYTES"}
    with pytest.raises((UnicodeDecodeError, TypeError, KeyError, ValueError)):
        # what a reader with encoding="bytes" gets: byte-string keys and raw data it cannot use
        d = pickle.loads(data, encoding="bytes")
        _ = d["v_template"]
    p = tmp_path / "SMPL_PY2.pkl"
    p.write_bytes(data)
    m = smpl.load(p)
    np.testing.assert_allclose(np.asarray(m.v_template), small_arrays["v_template"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.lbs_weights), small_arrays["weights"], rtol=1e-6)
    np.testing.assert_array_equal(m.faces, small_arrays["f"])
    assert list(m.parents) == SMPL_TREE


# ----------------------------------------------------------------------------- the tree, quaternions

def test_kinematic_tree_is_smpls(small_arrays, small_model):
    assert list(smpl.SMPL_PARENTS) == SMPL_TREE
    assert [int(p) for p in small_arrays["kintree_table"][0][1:]] == SMPL_TREE[1:]
    assert list(small_model.parents) == SMPL_TREE
    assert list(smpl.load("open").parents) == SMPL_TREE


def test_quaternions_with_negative_w_give_angles_in_0_pi(rng):
    q = rng.normal(size=(500, 4))
    q[:, 0] = -np.abs(q[:, 0])  # w < 0
    aa = np.asarray(R.quaternion_to_axis_angle(q))
    ang = np.linalg.norm(aa, axis=-1)
    assert np.all(ang >= 0) and np.all(ang <= np.pi + 1e-5)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # scipy is (x, y, z, w)
    np.testing.assert_allclose(Rotation.from_rotvec(aa).as_matrix(), ref.as_matrix(), atol=1e-5)
    np.testing.assert_allclose(ang, ref.magnitude(), atol=1e-5)


# ----------------------------------------------------------------------------- the regressor's target

def test_camera_frame_root_target_against_einsum_on_random_rotations():
    """The fast check of `camera_frame_targets`: random rotations (scipy), the root against a
    numpy einsum, its axis-angle against scipy's, the other joints untouched."""
    rot = Rotation.random(5 * 24, random_state=3).as_matrix().reshape(5, 24, 3, 3).astype(np.float32)
    cam_r = Rotation.random(5, random_state=4).as_matrix().astype(np.float32)
    tgt = jax.device_get(camera_frame_targets({"rotmat": rot, "cam_R": cam_r}))
    want = np.einsum("bij,bjk->bik", cam_r, rot[:, 0])
    np.testing.assert_allclose(tgt["rotmat"][:, 0], want, atol=1e-5)
    np.testing.assert_array_equal(tgt["rotmat"][:, 1:], rot[:, 1:])
    got = Rotation.from_rotvec(np.asarray(tgt["pose"][:, 0], np.float64)).as_matrix()
    np.testing.assert_allclose(got, want, atol=1e-4)


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_camera_frame_target_reproduces_the_pairs_keypoints(small_model_with_keypoints):
    model = small_model_with_keypoints
    cfg = ds.PairConfig(heatmaps=False)
    b = jax.device_get(ds.sample_pairs(jax.random.PRNGKey(11), model, cfg, 32))
    tgt = camera_frame_targets(b)
    # the root: cam_R @ R_root (numpy), other joints unchanged
    np.testing.assert_allclose(tgt["rotmat"][:, 0], np.einsum("bij,bjk->bik", b["cam_R"], b["rotmat"][:, 0]),
                               atol=1e-5)
    np.testing.assert_array_equal(np.asarray(tgt["rotmat"][:, 1:]), b["rotmat"][:, 1:])
    # the target body, posed with no translation, is the camera-frame body up to a shift
    out = smpl.forward(model, b["betas"], tgt["rotmat"])
    kp = np.asarray(smpl.keypoints(model, out))
    rel = kp - kp[:, :1]
    np.testing.assert_allclose(rel, b["keypoints3d"] - b["keypoints3d"][:, :1], atol=1e-4)
    # and its weak-perspective projection reproduces the pair's 2D keypoints
    vis = b["visible"]
    cam = fit_weak_perspective(kp, b["keypoints2d"], vis, cfg.heatmap_size)
    p2 = np.asarray(weak_perspective(kp, cam, cfg.heatmap_size))
    err = np.linalg.norm(p2 - b["keypoints2d"], axis=-1)
    # within about 1 heatmap px of 64: what weak perspective leaves of a perspective camera 2 m up
    assert np.sum(err * vis) / vis.sum() < 1.5, np.sum(err * vis) / vis.sum()
    assert np.all(np.asarray(cam)[:, 0] > 0)
    # the table-frame root would not: about 90 degrees off for a supine body
    wrong = smpl.keypoints(model, smpl.forward(model, b["betas"], b["rotmat"]))
    camw = fit_weak_perspective(wrong, b["keypoints2d"], vis, cfg.heatmap_size)
    errw = np.linalg.norm(np.asarray(weak_perspective(wrong, camw, cfg.heatmap_size)) - b["keypoints2d"], axis=-1)
    assert np.sum(errw * vis) / vis.sum() > 4.0, np.sum(errw * vis) / vis.sum()


# ----------------------------------------------------------------------------- augmentation

def test_a_flip_alone_is_fliplr_and_x_to_s_minus_1_minus_x(rng):
    """The augmentation's centre of flip, pinned: a flip and nothing else is `np.fliplr` of the
    image (RGB bilinear and depth nearest alike, exactly) and `x' = S - 1 - x`, `y' = y` for the
    joints, with the left/right twins swapped."""
    from patient_jax.data.augment import FLIP_PERM, AugConfig, augment_keypoints

    S = 32
    cfg = AugConfig(rotation_prob=0.0, scale=0.0, flip_prob=1.0, brightness=0.0, contrast=0.0, saturation=0.0)
    xy = rng.uniform(0, S - 1, size=(14, 2)).astype(np.float32)
    for C in (3, 1):
        img = rng.uniform(0.05, 0.95, size=(S, S, C)).astype(np.float32)
        out = augment_keypoints(jax.random.PRNGKey(0), {"image": jnp.asarray(img), "joints": jnp.asarray(xy),
                                                        "visible": jnp.arange(14.0)}, cfg)
        np.testing.assert_allclose(np.asarray(out["image"]), np.fliplr(img), atol=1e-5)
        want = np.stack([S - 1 - xy[:, 0], xy[:, 1]], -1)[FLIP_PERM]
        np.testing.assert_allclose(np.asarray(out["joints"]), want, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(out["visible"]), np.arange(14.0)[FLIP_PERM])


def test_augmentation_moves_pixels_and_joints_together(rng):
    """A blob drawn at joint 0 ends where the augmented joint 0 says (its left/right twin, joint 5,
    after a flip), for rotations, scales and flips, in RGB (bilinear) and depth (nearest)."""
    from patient_jax.data.augment import AugConfig, augment_keypoints

    S = 96
    g = np.arange(S, dtype=np.float64)
    X, Y = np.meshgrid(g, g)
    cfg = AugConfig(rotation=40.0, rotation_prob=1.0, scale=0.3, flip_prob=0.5)
    flipped = 0
    for i in range(12):
        xy = rng.uniform(30, 66, size=(14, 2)).astype(np.float32)
        blob = np.exp(-((X - xy[0, 0]) ** 2 + (Y - xy[0, 1]) ** 2) / (2 * 3.0 ** 2))
        for C in (3, 1):
            img = np.repeat(blob[..., None], C, -1).astype(np.float32) * (1.0 if C == 3 else 2.0)
            ex = {"image": jnp.asarray(img), "joints": jnp.asarray(xy), "visible": jnp.ones(14)}
            out = augment_keypoints(jax.random.PRNGKey(i), ex, dataclasses.replace(
                cfg, brightness=0.0, contrast=0.0, saturation=0.0))
            im = np.asarray(out["image"])[..., 0].astype(np.float64)
            im = np.where(im > 0.2 * im.max(), im, 0.0)
            c = np.array([(im * X).sum(), (im * Y).sum()]) / im.sum()
            j = np.asarray(out["joints"])
            d0, d5 = np.linalg.norm(j[0] - c), np.linalg.norm(j[5] - c)
            assert min(d0, d5) < (0.25 if C == 3 else 0.6), (i, C, d0, d5)
            if C == 3:
                flipped += d5 < d0
    assert 0 < flipped < 12  # both branches were taken
