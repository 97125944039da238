"""The depth network's input: the height above the fitted mattress plane, its validity channel
and the crop jitter, against numpy on hand-made frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from patient_jax.data.augment import AugConfig, augment_keypoints
from patient_jax.data.inputs import DEPTH_UNIT, HEIGHT_RANGE, network_height
from patient_jax.geometry.table import table_height

H, W = 120, 100
K = np.array([[110.0, 0.0, 49.5], [0.0, 110.0, 59.5], [0.0, 0.0, 1.0]])


def _frame(floor_below: float, tilt=(0.06, -0.04), cam=2.0, holes=True):
    """A tilted mattress plane `cam` m from the camera, a 0.25 m box on it, the floor
    `floor_below` m under the mattress outside it, a few holes. Returns (depth, true height,
    valid) from ray-plane intersections in numpy."""
    n = np.array([tilt[0], tilt[1], -1.0])
    n /= np.linalg.norm(n)  # the mattress's unit normal, towards the camera
    p0 = np.array([0.0, 0.0, cam])  # a point of the mattress plane
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)

    def hit(offset):  # the depth (z) of the plane n . P = n . p0 + offset along each ray
        return (n @ p0 + offset) / (rays @ n)

    mattress = (np.abs(u - W / 2) < 0.36 * W) & (np.abs(v - H / 2) < 0.42 * H)
    box = (np.abs(u - W / 2 - 4) < 0.12 * W) & (np.abs(v - H / 2 + 6) < 0.2 * H)
    # heights above the plane: the mattress 0, the box 0.25, the floor -floor_below
    height = np.where(box, 0.25, np.where(mattress, 0.0, -floor_below))
    z = hit(height)  # n . P = n . p0 + h: a plane parallel to the mattress, h above it
    valid = np.ones_like(z, bool)
    if holes:
        valid[10:14, 20:26] = False
        valid[70, 40:60] = False
    return np.where(valid, z, 0.0).astype(np.float32), np.where(valid, height, 0.0), valid


def test_table_height_matches_numpy_on_a_tilted_plane_with_holes():
    depth, height, valid = _frame(0.75)
    h, ok = (np.asarray(a) for a in table_height(depth, K))
    np.testing.assert_array_equal(ok, valid)
    assert np.all(h[~valid] == 0)
    np.testing.assert_allclose(h[valid], height[valid], atol=2e-3)  # the fit recovers the tilted plane
    # the network input: clipped heights in DEPTH_UNIT, 0 and invalid where missing
    x = np.asarray(network_height(h[None, ..., None], ok[None, ..., None]))[0]
    want = np.where(valid, np.clip(height, *HEIGHT_RANGE) / DEPTH_UNIT, 0.0)
    np.testing.assert_allclose(x[..., 0], want, atol=2e-3 / DEPTH_UNIT)
    np.testing.assert_array_equal(x[..., 1], valid.astype(np.float32))


def test_the_input_does_not_change_with_the_floor_or_the_camera_height():
    outs = []
    for floor, cam in ((0.75, 2.0), (1.1, 2.0), (0.75, 2.6)):
        depth, _, _ = _frame(floor, cam=cam)
        h, ok = table_height(depth, K)
        outs.append(np.asarray(network_height(h[None, ..., None], ok[None, ..., None]))[0])
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-2)  # the floor is clipped to the same level
    np.testing.assert_allclose(outs[2], outs[0], atol=1e-2)
    # while the depth itself moved by 0.35 and 0.6 m
    assert abs(float(np.median(_frame(0.75, cam=2.6)[0])) - float(np.median(_frame(0.75)[0]))) > 0.5


def test_network_height_clips_and_marks_validity():
    h = jnp.array([-2.0, -0.3, 0.0, 0.4, 1.0, 3.0])[:, None]
    v = jnp.array([1, 1, 1, 1, 0, 1])[:, None]
    x = np.asarray(network_height(h, v))
    np.testing.assert_allclose(x[:, 0], np.array([-0.3, -0.3, 0.0, 0.4, 0.0, 1.0]) / DEPTH_UNIT, atol=1e-6)
    np.testing.assert_array_equal(x[:, 1], [1, 1, 1, 1, 0, 1])


def _marker_crop(S, centre):
    img = np.zeros((S, S, 3), np.float32)
    img[centre[1], centre[0]] = 1.0
    return img


def test_crop_jitter_statistics_match_its_config():
    # an input crop with context 1.5 around the nominal one; the jitter's shift and log scale are
    # recovered from where the crop's centre and a second point land in the output
    Si, S = 48, 32
    cfg = AugConfig(rotation_prob=0.0, scale=0.0, flip_prob=0.0, brightness=0.0, contrast=0.0, saturation=0.0,
                    context=1.5, out_size=S, shift_mean=(0.03, -0.02), shift_std=(0.05, 0.08), log_scale_mean=0.1,
                    log_scale_std=0.12, jitter_clip=4.0)
    ci = (Si - 1) / 2
    pts = jnp.array([[ci, ci], [ci + 8.0, ci]])  # the input crop's centre, and a point 8 px right of it
    n = 4000
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    ex = {"image": jnp.zeros((Si, Si, 3)), "joints": jnp.tile(pts[None], (1, 7, 1))[0], "visible": jnp.ones(14)}
    out = jax.jit(jax.vmap(lambda k: augment_keypoints(k, ex, cfg)["joints"]))(keys)
    out = np.asarray(out)[:, :2]
    side_i = Si / cfg.context  # the nominal crop's side in input px
    k = (out[:, 1, 0] - out[:, 0, 0]) / 8.0  # output px per input px = S / (side_i * exp(log_scale))
    log_scale = np.log(S / (side_i * k))
    # the input's centre lands at c - k * shift * side_i
    shift = -(out[:, 0] - (S - 1) / 2) / (k[:, None] * side_i)
    np.testing.assert_allclose(shift.mean(0), cfg.shift_mean, atol=0.005)
    np.testing.assert_allclose(shift.std(0), cfg.shift_std, rtol=0.05)
    np.testing.assert_allclose(log_scale.mean(), cfg.log_scale_mean, atol=0.008)
    np.testing.assert_allclose(log_scale.std(), cfg.log_scale_std, rtol=0.05)
    # cut at jitter_clip sigmas
    clipped = dataclasses_replace(cfg, jitter_clip=1.0)
    out = np.asarray(jax.jit(jax.vmap(lambda k: augment_keypoints(k, ex, clipped)["joints"]))(keys))[:, :2]
    k = (out[:, 1, 0] - out[:, 0, 0]) / 8.0
    assert np.abs(np.log(S / (side_i * k)) - 0.1).max() <= 0.12 + 1e-4


def dataclasses_replace(cfg, **kw):
    import dataclasses
    return dataclasses.replace(cfg, **kw)


def test_without_jitter_the_context_crop_maps_onto_the_nominal_crop():
    # a bright pixel at input px p lands at (p - ci) * S / side_i + c: the nominal crop's centre at the output's
    Si, S = 48, 32
    cfg = AugConfig(enabled=False, context=1.5, out_size=S)
    img = _marker_crop(Si, (30, 20))
    ex = {"image": jnp.asarray(img), "joints": jnp.tile(jnp.array([[30.0, 20.0]]), (14, 1)), "visible": jnp.ones(14)}
    out = augment_keypoints(jax.random.PRNGKey(0), ex, cfg)
    ci, c = (Si - 1) / 2, (S - 1) / 2
    want = (np.array([30.0, 20.0]) - ci) * S / (Si / 1.5) + c
    np.testing.assert_allclose(np.asarray(out["joints"][0]), want, atol=1e-5)
    assert out["image"].shape == (S, S, 3)
    with pytest.raises(ValueError, match="context"):
        AugConfig(context=0.5)
