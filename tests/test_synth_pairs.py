"""data_synth: lying poses, pose banks, and the synthetic training pairs."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import data_synth as ds
import smpl
from data_synth import poses

CFG = ds.PairConfig()
B = 64  # one config and batch size for most tests: XLA compiles the generator once


@pytest.fixture(scope="module")
def model():
    return smpl.load("open")


@pytest.fixture(scope="module")
def batch(model):
    return jax.tree_util.tree_map(np.asarray, ds.sample_pairs(jax.random.PRNGKey(0), model, CFG, B))


def test_shapes(batch):
    expect = dict(heatmaps=(B, 64, 64, 14), betas=(B, 10), pose=(B, 24, 3), rotmat=(B, 24, 3, 3), rot6d=(B, 24, 6),
                  joints3d=(B, 24, 3), keypoints3d=(B, 14, 3), keypoints2d=(B, 14, 2), visible=(B, 14),
                  cam_K=(B, 3, 3), cam_R=(B, 3, 3), cam_t=(B, 3), transl=(B, 3))
    for k, shape in expect.items():
        assert batch[k].shape == shape, k


def test_keypoints2d_are_the_numpy_projection_of_keypoints3d(batch):
    K, X = batch["cam_K"], batch["keypoints3d"].astype(np.float64)
    uvw = np.einsum("bij,bkj->bki", K.astype(np.float64), X)
    np.testing.assert_allclose(batch["keypoints2d"], uvw[..., :2] / uvw[..., 2:], atol=1e-3)
    assert np.all(X[..., 2] > 1.0)  # in front of a camera >1 m above


def test_targets_consistent_with_smpl(model, batch):
    """keypoints3d / joints3d are the posed model's, moved into the camera frame."""
    out = smpl.forward(model, batch["betas"], batch["pose"], batch["transl"])
    kp_w = np.asarray(smpl.keypoints(model, out))
    kp_c = np.einsum("bij,bkj->bki", batch["cam_R"], kp_w) + batch["cam_t"][:, None]
    np.testing.assert_allclose(batch["keypoints3d"], kp_c, atol=1e-4)
    j_c = np.einsum("bij,bkj->bki", batch["cam_R"], np.asarray(out.joints)) + batch["cam_t"][:, None]
    np.testing.assert_allclose(batch["joints3d"], j_c, atol=1e-4)
    np.testing.assert_allclose(batch["rotmat"], Rotation.from_rotvec(batch["pose"].reshape(-1, 3)).as_matrix()
                               .reshape(B, 24, 3, 3), atol=1e-5)
    np.testing.assert_allclose(batch["rot6d"][..., :3], batch["rotmat"][..., :, 0], atol=1e-6)


def test_clean_heatmap_peaks_at_the_keypoints(batch):
    cfg = ds.PairConfig(jitter_px=0.0, dropout_prob=0.0, swap_prob=0.0, outlier_prob=0.0,
                        amplitude_range=(1.0, 1.0), sigma_range=(1.0, 1.0))
    kp, vis = jnp.asarray(batch["keypoints2d"]), jnp.asarray(batch["visible"])
    def draw(k, v):
        xy, vis, sig, amp = ds.pairs._heatmap_inputs(jax.random.PRNGKey(0), k, v, cfg)
        return ds.draw_heatmaps(xy, vis, cfg.heatmap_size, sig, amp)
    hms = jax.vmap(draw)(kp, vis)
    hms = np.asarray(hms)
    for b in range(B):
        for k in range(14):
            if batch["visible"][b, k]:
                y, x = np.unravel_index(np.argmax(hms[b, :, :, k]), hms.shape[1:3])
                assert abs(x - kp[b, k, 0]) <= 0.5 + 1e-4 and abs(y - kp[b, k, 1]) <= 0.5 + 1e-4
                assert hms[b, :, :, k].max() > 0.6
            else:
                assert hms[b, :, :, k].max() == 0
    # clean_heatmaps (the regressor's held-out set) draws exactly what the clean config draws
    np.testing.assert_allclose(np.asarray(ds.clean_heatmaps(batch, CFG)), hms, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="pairs need 'visible'"):
        ds.clean_heatmaps({"keypoints2d": kp}, CFG)


def test_chunked_sampling_gives_the_same_pairs(model):
    """sample_pairs(..., chunk=B) runs the batch-B function (compiled once here) over padded chunks."""
    key = jax.random.PRNGKey(5)
    got = ds.sample_pairs(key, model, CFG, 100, chunk=B)
    keys = jax.random.split(key, 100)
    first = ds.pairs._sample_keys(keys[:B], model, CFG, None)
    rest = ds.pairs._sample_keys(jnp.concatenate([keys[B:], keys[:2 * B - 100]]), model, CFG, None)
    assert got["heatmaps"].shape == (100, 64, 64, 14)
    for k in ("keypoints2d", "betas", "heatmaps"):
        np.testing.assert_array_equal(got[k][:B], np.asarray(first[k]))
        np.testing.assert_array_equal(got[k][B:], np.asarray(rest[k])[:100 - B])


def test_heatmaps_separable_gaussian_against_numpy():
    xy = jnp.array([[10.3, 20.7], [40.0, 5.5]])
    hm = np.asarray(ds.draw_heatmaps(xy, jnp.array([1.0, 0.0]), 64, 2.5, 0.8))
    yy, xx = np.mgrid[0:64, 0:64]
    ref = 0.8 * np.exp(-((xx - 10.3) ** 2 + (yy - 20.7) ** 2) / (2 * 2.5 ** 2))
    np.testing.assert_allclose(hm[..., 0], ref, atol=1e-6)
    assert np.all(hm[..., 1] == 0)


def test_batched_heatmaps_equal_the_per_example_pairs(model, batch):
    """sample_pairs draws its heatmaps in a second computation (performance issue): the same
    values as sample_pair's, one example at a time, and as numpy Gaussians of the augmented
    keypoints that sample_pair's own heatmap inputs give."""
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    one = jax.jit(ds.sample_pair, static_argnums=2)
    yy, xx = np.mgrid[0:64, 0:64]
    for i in (0, 1, 2):
        single = one(keys[i], model, CFG)
        np.testing.assert_allclose(batch["heatmaps"][i], np.asarray(single["heatmaps"]), rtol=1e-5, atol=1e-6)
        _, (xy, vis, sig, amp) = ds.pairs._pair_and_heatmap_inputs(keys[i], model, CFG, None, None)
        xy, vis, sig, amp = (np.asarray(a, np.float64) for a in (xy, vis, sig, amp))
        ref = (amp * vis)[None, None] * np.exp(-((xx[..., None] - xy[:, 0]) ** 2 + (yy[..., None] - xy[:, 1]) ** 2)
                                               / (2 * sig ** 2))
        np.testing.assert_allclose(batch["heatmaps"][i], ref, atol=2e-5)


def test_visibility_flags(batch):
    kp = batch["keypoints2d"]
    inside = np.all((kp >= -0.5) & (kp < 63.5), axis=-1)
    assert np.all(batch["visible"][~inside] == 0)
    assert batch["visible"].mean() > 0.8


def test_same_key_same_pair_and_different_keys_differ(model, batch):
    a = ds.sample_pairs(jax.random.PRNGKey(0), model, CFG, B)
    c = ds.sample_pairs(jax.random.PRNGKey(1), model, CFG, B)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), batch[k])
    assert not np.allclose(np.asarray(a["pose"]), np.asarray(c["pose"]))
    # and the unbatched function gives the same pair as its vmapped form
    one = jax.jit(ds.sample_pair, static_argnums=2)(jax.random.split(jax.random.PRNGKey(0), B)[3], model, CFG)
    np.testing.assert_allclose(np.asarray(one["keypoints2d"]), batch["keypoints2d"][3], atol=1e-4)


def test_stream_example_independent_of_batch_size_and_resumable(model):
    s64 = ds.PairStream(model, CFG, seed=3, epoch_size=512, batch_size=64)
    s32 = ds.PairStream(model, CFG, seed=3, epoch_size=512, batch_size=32, start_step=2)
    b64 = next(s64)  # examples 0..63 of epoch 0
    b32 = next(s32)  # examples 64..95 (resumed at step 2)
    np.testing.assert_allclose(np.asarray(s32.batch(1)["pose"]), np.asarray(b64["pose"][32:]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(b32["heatmaps"]), np.asarray(s64.batch(1)["heatmaps"][:32]), atol=2e-5)
    # a new epoch is new data
    e1 = s64.batch(s64.steps_per_epoch)
    assert not np.allclose(np.asarray(e1["pose"]), np.asarray(b64["pose"]))
    assert len(s64) == 8 and s32.step == 3


def test_no_nan_over_20000_pairs_and_betas_statistics(model):
    cfg = CFG
    stream = ds.PairStream(model, cfg, seed=11, epoch_size=20_032, batch_size=B)
    betas = []
    for _ in range(len(stream)):
        b = next(stream)
        for k, v in b.items():
            assert np.all(np.isfinite(np.asarray(v))), k
        betas.append(np.asarray(b["betas"]))
    betas = np.concatenate(betas)
    assert len(betas) == 20_032
    np.testing.assert_allclose(betas.mean(0), 0, atol=0.06)
    np.testing.assert_allclose(betas.std(0), cfg.betas_sigma, rtol=0.03)


def test_sampled_poses_respect_joint_limits():
    out = jax.jit(jax.vmap(poses.sample_pose))(jax.random.split(jax.random.PRNGKey(1), 4000))
    lim = poses.joint_limits()
    e = np.asarray(out["euler"])[:, 1:]
    assert np.all(e >= lim[1:, :, 0] - 1e-6) and np.all(e <= lim[1:, :, 1] + 1e-6)
    # and the axis-angle pose is that rotation (scipy's intrinsic XYZ as the reference)
    p = np.asarray(out["pose"])[:, 1:].reshape(-1, 3)
    ref = Rotation.from_euler("XYZ", e.reshape(-1, 3)).as_matrix()
    np.testing.assert_allclose(Rotation.from_rotvec(p).as_matrix(), ref, atol=2e-5)
    # categories appear in about their proportions
    frac = np.bincount(np.asarray(out["lying"]), minlength=4) / 4000
    np.testing.assert_allclose(frac, [0.6, 0.15, 0.15, 0.1], atol=0.03)
    # prone: no hand under the body, no knees drawn up, hips near neutral, feet plantarflexed (the documented
    # ranges); every other lying class keeps every category in about its proportion
    lying, arms_l, arms_r = (np.asarray(out[k]) for k in ("lying", "arms_left", "arms_right"))
    prone, legs = lying == 3, np.asarray(out["legs"])
    allowed = [poses.ARMS.index("by_side"), poses.ARMS.index("above_head")]
    assert prone.sum() > 300 and np.isin(arms_l[prone], allowed).all() and np.isin(arms_r[prone], allowed).all()
    assert not np.any(legs[prone] == poses.LEGS.index("knees_up"))
    np.testing.assert_allclose(np.bincount(arms_l[prone], minlength=5)[allowed] / prone.sum(), [0.7, 0.3], atol=0.06)
    N = smpl.SMPL_JOINT_NAMES
    ep = np.asarray(out["euler"])[prone]
    for name in ("L_Hip", "R_Hip"):
        x = ep[:, N.index(name), 0]
        assert x.min() >= -0.1 - 1e-6 and x.max() <= 0.15 + 1e-6 and np.ptp(x) > 0.2
    for name in ("L_Ankle", "R_Ankle"):
        x = ep[:, N.index(name), 0]
        assert x.min() >= 0.55 - 1e-6 and x.max() <= 0.8 + 1e-6
    rest = ~prone
    np.testing.assert_allclose(np.bincount(arms_l[rest], minlength=5) / rest.sum(), [0.35, 0.15, 0.15, 0.15, 0.2],
                               atol=0.03)
    np.testing.assert_allclose(np.bincount(legs[rest], minlength=4) / rest.sum(), [0.5, 0.25, 0.1, 0.15], atol=0.03)
    assert np.asarray(out["euler"])[rest][:, N.index("L_Ankle"), 0].min() < 0.0  # the supine range, unchanged
    with pytest.raises(ValueError, match="arm_probs .* prone"):
        poses.sample_pose(jax.random.PRNGKey(0), arm_probs=(0.0, 0.5, 0.5, 0.0, 0.0))


def test_lying_orientation(model):
    """Supine: face up, head towards -z of the table; prone: face down."""
    out = jax.jit(jax.vmap(poses.sample_pose))(jax.random.split(jax.random.PRNGKey(2), 4000))
    N = smpl.SMPL_JOINT_NAMES
    j = np.asarray(smpl.joints(model, np.zeros(10), out["pose"]))
    head_dir = j[:, N.index("Head")] - j[:, N.index("Pelvis")]
    assert np.all(head_dir[:, 2] < -0.3)  # along the table
    R0 = Rotation.from_rotvec(np.asarray(out["pose"])[:, 0]).as_matrix()
    face = R0[:, :, 2]  # body +z (front) in the table frame
    lying = np.asarray(out["lying"])
    assert np.all(face[lying == 0, 1] > 0.9) and np.all(face[lying == 3, 1] < -0.9)
    assert np.all(np.abs(face[(lying == 1) | (lying == 2), 1]) < 0.3)


def test_amass_and_straps_banks(model, tmp_path):
    rng = np.random.default_rng(0)
    amass = tmp_path / "walk_poses.npz"
    np.savez(amass, poses=(0.3 * rng.normal(size=(20, 156))).astype(np.float32), trans=np.zeros((20, 3)),
             betas=np.zeros(16), gender="neutral", mocap_framerate=120.0)
    bank = poses.load_amass(amass)
    assert bank.shape == (20, 24, 3)
    np.testing.assert_array_equal(bank.reshape(20, 72)[:, :66], np.load(amass)["poses"][:, :66])
    assert np.all(bank[:, 22:] == 0)
    straps = tmp_path / "straps.npz"
    np.savez(straps, poses=rng.normal(size=(5, 72)).astype(np.float32), shapes=np.zeros((5, 10)))
    assert poses.load_pose_bank(straps).shape == (5, 24, 3)
    # mixing at cfg.bank_ratio (0.5): bank poses keep their joint rotations (joints 1..)
    b = ds.sample_pairs(jax.random.PRNGKey(0), model, CFG, B, pose_bank=jnp.asarray(bank))
    body = np.asarray(b["pose"])[:, 1:]
    d = np.abs(body[:, None] - bank[None, :, 1:]).max(axis=(2, 3)).min(1)
    from_bank = np.asarray(b["lying"]) == -1
    assert np.all(d[from_bank] < 1e-6) and np.all(d[~from_bank] > 1e-3)
    assert 0.3 < from_bank.mean() < 0.7
    with pytest.raises(ValueError, match="poses"):
        np.savez(tmp_path / "bad.npz", trans=np.zeros(3))
        poses.load_amass(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        poses.load_amass(tmp_path / "missing.npz")


def test_config_and_argument_errors(model):
    with pytest.raises(ValueError, match="betas_sigma"):
        ds.PairConfig(betas_sigma=0)
    with pytest.raises(ValueError, match="multiple"):
        ds.PairConfig(input_size=250)
    with pytest.raises(ValueError, match="dropout_prob"):
        ds.PairConfig(dropout_prob=1.5)
    with pytest.raises(ValueError, match="batch_size"):
        ds.PairStream(model, batch_size=0)
    with pytest.raises(ValueError, match="pose_bank"):
        ds.PairStream(model, pose_bank=np.zeros((3, 10)))


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_stream_sharded_over_two_devices():
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, numpy as np, smpl, data_synth as ds
        from jax.sharding import Mesh
        mesh = Mesh(np.array(jax.devices()), ("data",))
        m = smpl.load("open")
        cfg = ds.PairConfig(heatmaps=False)
        s = ds.PairStream(m, cfg, seed=1, epoch_size=64, batch_size=8, mesh=mesh)
        
        b = next(s)
        assert len(b["pose"].sharding.device_set) == 2, b["pose"].sharding
        ref = ds.PairStream(m, cfg, seed=1, epoch_size=64, batch_size=8).batch(0)
        np.testing.assert_allclose(np.asarray(b["pose"]), np.asarray(ref["pose"]), atol=1e-6)
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_official_smpl_layout_file_and_cli_grid(tmp_path):
    """An official-layout SMPL .pkl (random arrays, posedirs included) works end to end,
    through `patient-jax synth-pairs`, and its targets agree with smpl.forward."""
    import json

    import cv2

    from patient_jax.app.cli import main
    from smpl.testing import random_model

    path = smpl.save_pkl(random_model(seed=5), tmp_path / "SMPL_NEUTRAL.pkl")
    out = tmp_path / "grid"
    assert main(["synth-pairs", "--model", str(path), "--n", "5", "--size", "96", "--out", str(out)]) == 0
    img = cv2.imread(str(out / "pairs.png"))
    assert img.shape == (2 * 96, 4 * 2 * 96, 3)  # 5 tiles in rows of 4, heatmap + mesh per tile
    assert json.loads((out / "pairs.json").read_text())["n"] == 5
    b = dict(np.load(out / "pairs.npz"))
    m = smpl.load(path)
    assert m.posedirs is not None
    o = smpl.forward(m, b["betas"], b["pose"], b["transl"])
    kp_c = np.einsum("bij,bkj->bki", b["cam_R"], np.asarray(smpl.keypoints(m, o))) + b["cam_t"][:, None]
    np.testing.assert_allclose(b["keypoints3d"], kp_c, atol=1e-4)
    assert np.isfinite(b["heatmaps"]).all() and b["heatmaps"].shape == (5, 64, 64, 14)
    assert main(["synth-pairs", "--n", "0", "--out", str(out)]) == 2


def test_measured_residuals_move_the_gaussians_and_set_their_amplitude(model):
    """With residual_ratio 1, every heatmap is one row of the measured table: its Gaussian peaks
    at keypoints2d + error x heatmap size and its height is confidence_amplitude(confidence)."""
    import dataclasses

    rs = np.random.default_rng(0)
    err = rs.uniform(-0.05, 0.05, (3, 14, 2)).astype(np.float32)
    err[:] = err[:1]  # every row the same error: the peak is known whichever row is drawn
    conf = np.tile(np.linspace(0.02, 0.4, 14, dtype=np.float32), (3, 1))
    cfg = dataclasses.replace(CFG, residual_ratio=1.0, conf_ref=0.2, crop_shift_jitter=0.0)
    b = jax.tree_util.tree_map(np.asarray, ds.sample_pairs(jax.random.PRNGKey(4), model, cfg, 8,
                                                           residuals={"error": err, "confidence": conf}))
    h = cfg.heatmap_size
    want_amp = np.clip(conf[0] / 0.2, ds.pairs.MIN_AMPLITUDE, 1.0)
    for i in range(8):
        for k in range(14):
            xy = b["keypoints2d"][i, k] + err[0, k] * h
            if not (b["visible"][i, k] and np.all((xy > 3) & (xy < h - 4))):
                continue
            hm = b["heatmaps"][i, :, :, k]
            y, x = np.unravel_index(np.argmax(hm), hm.shape)
            assert abs(x - xy[0]) <= 0.51 and abs(y - xy[1]) <= 0.51
            np.testing.assert_allclose(hm.max(), want_amp[k] * np.exp(-0.5 * ((x - xy[0]) ** 2 + (y - xy[1]) ** 2)
                                                                      / cfg.sigma ** 2), rtol=1e-4)
    with pytest.raises(ValueError, match="residuals"):
        ds.sample_pairs(jax.random.PRNGKey(4), model, cfg, 8, residuals={"error": err[:, :13]})
    with pytest.raises(ValueError, match="needs residuals"):
        ds.PairStream(model, cfg, batch_size=8, epoch_size=64)
    np.testing.assert_allclose(np.asarray(ds.pairs.confidence_amplitude(jnp.array([0.0, 0.1, 0.5]), 0.2)),
                               [ds.pairs.MIN_AMPLITUDE, 0.5, 1.0])
    np.testing.assert_allclose(np.asarray(ds.pairs.confidence_amplitude(jnp.array([0.0, 0.5]), 0.0)), [1.0, 1.0])
