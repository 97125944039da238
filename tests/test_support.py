"""The trunk's support gap (`data_synth.support`) against numpy on the open body model, with hand
cases (a supine body resting on its back, one arm pointed down into the mattress); the scenes'
poses drawn until the trunk rests (`SceneConfig.pose_tries`) against their first draws; the
per-class summaries (`data_synth.scene_support`) against their scenes."""

import dataclasses

import jax
import numpy as np
import pytest

import smpl
from data_synth import scene as S
from data_synth import scene_support, support
from data_synth.poses import LYING, lying_pose
from smpl.model import SMPL_JOINT_NAMES


@pytest.fixture(scope="module")
def model():
    return smpl.load("open")


def _numpy_gap(model, betas, pose):
    """The gap from the posed vertices, in numpy: trunk = vertices with at least half of their
    skinning weight on the pelvis and the spine joints, by name."""
    v = np.asarray(smpl.forward(model, betas, pose).vertices)[..., 1]
    w = np.asarray(model.lbs_weights)
    cols = [SMPL_JOINT_NAMES.index(n) for n in ("Pelvis", "Spine1", "Spine2", "Spine3")]
    trunk = w[:, cols].sum(1) >= 0.5
    return v[..., trunk].min(-1) - v.min(-1)


def test_support_gap_against_numpy_and_hand_cases(model):
    supine = lying_pose()
    arm_down = supine.copy()
    # the left arm from +X (T-pose) to the body's back (-Z), which the supine root turns to -Y:
    # straight down into the mattress
    arm_down[SMPL_JOINT_NAMES.index("L_Shoulder")] = [0.0, np.pi / 2, 0.0]
    poses = np.stack([supine, arm_down]).astype(np.float32)
    betas = np.zeros((2, 10), np.float32)
    got = np.asarray(support.support_gap(model, betas, poses))
    np.testing.assert_allclose(got, _numpy_gap(model, betas, poses), atol=1e-6)
    assert got.shape == (2,)
    # resting on its back: the trunk (or as low as the heels) is the lowest part
    assert 0.0 <= got[0] < 0.02, got
    # an arm of about 0.55 m from a shoulder about 0.1 m above the back: the trunk floats by
    # most of the arm's length
    assert 0.3 < got[1] < 0.7, got
    # a model passed through a jit (traced weights) gives the same gap
    g_jit = jax.jit(lambda m, b, p: support.support_gap(m, b, p))(model, betas, poses)
    np.testing.assert_allclose(np.asarray(g_jit), got, atol=1e-6)


def test_measure_support_summaries_match_its_scenes(model):
    res = scene_support.measure_support(jax.random.key(3), model, n=8, batch=8)
    rows = res["per_scene"]
    assert len(rows) == 8 and res["n"] == 8
    assert sum(res["classes"][c]["n"] for c in LYING) == 8
    gaps = np.array([r["gap_cm"] for r in rows])
    lying = np.array([r["lying"] for r in rows])
    assert np.all(gaps >= 0)
    a = res["classes"]["all"]
    assert a["median_cm"] == pytest.approx(np.median(gaps), abs=1e-4)
    assert a["p90_cm"] == pytest.approx(np.percentile(gaps, 90), abs=1e-4)
    assert a["frac_above_3cm"] == pytest.approx((gaps > 3).mean())
    assert a["frac_above_10cm"] == pytest.approx((gaps > 10).mean())
    assert sum(a["lowest_part_when_floating"].values()) == int((gaps > 10).sum())
    for c in LYING:
        sel = lying == c
        if sel.any():
            assert res["classes"][c]["median_cm"] == pytest.approx(np.median(gaps[sel]), abs=1e-4)
    # the same key gives the same scenes
    again = scene_support.measure_support(jax.random.key(3), model, n=8, batch=8)
    assert [r["gap_cm"] for r in again["per_scene"]] == pytest.approx(list(gaps), abs=1e-4)


def test_scene_poses_drawn_until_the_trunk_rests(model):
    keys = jax.random.split(jax.random.key(11), 8)
    cfg = S.SceneConfig()
    assert cfg.pose_tries > 1
    rest = S.sample_scenes(keys, model, cfg)
    first = S.sample_scenes(keys, model, dataclasses.replace(cfg, pose_tries=1))
    np.testing.assert_array_equal(np.asarray(rest["lying"]), np.asarray(first["lying"]))
    betas = np.asarray(rest["betas"])
    g_rest = _numpy_gap(model, betas, np.asarray(rest["pose"]))
    g_first = _numpy_gap(model, betas, np.asarray(first["pose"]))
    lying = np.asarray(rest["lying"])
    limit = np.asarray(cfg.max_support_gap)[lying]
    # the first draw is the first candidate: never a larger gap than it
    assert np.all(g_rest <= g_first + 1e-6), (g_rest, g_first)
    # a first draw that rests is kept, and with it the whole scene
    kept = g_first <= limit - 1e-4
    assert kept.any() and (~kept).any(), (g_first, lying)  # this seed has both
    for k in ("pose", "transl", "depth_R", "depth_t", "coverage"):
        np.testing.assert_array_equal(np.asarray(rest[k])[kept], np.asarray(first[k])[kept], err_msg=k)
    # the others rest now (supine within 3 cm, lateral within 8), or are the best of the draws
    assert np.all(g_rest[~kept] < g_first[~kept])
    supine = lying == 0
    assert np.all(g_rest[supine] <= 0.03 + 1e-6), g_rest[supine]
    # the scene's placement used the chosen pose: its lowest vertex sits `sink` below the top
    out = jax.vmap(lambda b, p: smpl.forward(model, b, p).vertices)(rest["betas"], rest["pose"])
    low = (np.asarray(out) + np.asarray(rest["transl"])[:, None]).min(1)[:, 1]
    np.testing.assert_allclose(low, -np.asarray(rest["sink"]), atol=1e-5)


def test_support_errors(model):
    with pytest.raises(ValueError, match="n and batch must be >= 1"):
        scene_support.measure_support(jax.random.key(0), model, n=0)
    pose = np.zeros((24, 3), np.float32)
    bad_pose = pose.copy()
    bad_pose[5, 1] = np.nan
    with pytest.raises(ValueError, match="support_gap: pose: must be finite"):
        support.support_gap(model, np.zeros(10, np.float32), bad_pose)
    with pytest.raises(ValueError, match=r"vertices must be \[\.\.\., \d+, 3\]"):
        support.vertex_support_gap(model, np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="pose_tries must be an int >= 1"):
        S.SceneConfig(pose_tries=0)
    with pytest.raises(ValueError, match="max_support_gap must be 4 gaps"):
        S.SceneConfig(max_support_gap=(0.03, 0.08))
    bad = dataclasses.replace(model, lbs_weights=np.ones((np.asarray(model.lbs_weights).shape[0], 5), np.float32))
    with pytest.raises(ValueError, match=r"lbs_weights must be \[V, 24\]"):
        support.trunk_vertices(bad)
