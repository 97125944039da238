"""The evaluation helpers behind experiments/evaluate.py, against hand-made cases and numpy."""

import numpy as np
import pytest

from patient_jax.datasets import joint_depths
from data_synth.slp_layout import KEYPOINT_NAMES as JOINT_NAMES
from patient_jax.evaluate.keypoints import fuse, joint_oracle, keypoint_table, oracle_scores, pixels_to_cm


def test_joint_depths_median_of_the_valid_window():
    d = np.zeros((20, 30), np.float32)
    d[5:12, 10:17] = 2.0
    d[8, 13] = 9.0  # one outlier inside the window: the median ignores it
    d[9, 14] = 0.0  # a missing pixel: skipped
    j = np.array([[13.2, 8.4], [0.0, 0.0], [40.0, 5.0], [29.6, 19.6]])
    z = joint_depths(d, j)
    assert z[0] == 2.0
    assert z[1] == 0.0 and z[2] == 0.0  # nothing valid there; a window wholly outside the frame
    d[17:, 27:] = 1.5
    assert joint_depths(d, j)[3] == 1.5  # the window clipped at the frame's corner
    with pytest.raises(ValueError, match=r"depth \[H, W\] and joints \[K, 2\]"):
        joint_depths(d, j[:, :1])


def test_pixels_to_cm_is_err_z_over_f():
    err = np.array([[10.0, 4.0], [1.0, 2.0]])
    z = np.array([[2.0, 0.0], [1.0, 3.0]])
    cm = pixels_to_cm(err, z, np.array([[400.0], [200.0]]))
    np.testing.assert_allclose(cm[0, 0], 10 * 2 / 400 * 100)
    assert np.isnan(cm[0, 1])
    np.testing.assert_allclose(cm[1], [1 * 1 / 200 * 100, 2 * 3 / 200 * 100])
    np.testing.assert_allclose(pixels_to_cm(err, z, 400.0)[1, 1], 2 * 3 / 400 * 100)


def test_fuse_and_the_oracle():
    rng = np.random.default_rng(0)
    hr, hd = rng.uniform(size=(3, 4, 4, 14)), rng.uniform(size=(3, 4, 4, 14))
    s = np.array([1.0, 0.0, 0.25])
    f = fuse(hr, hd, s)
    np.testing.assert_allclose(f[0], hr[0], rtol=1e-6)
    np.testing.assert_allclose(f[1], hd[1], rtol=1e-6)
    np.testing.assert_allclose(f[2], 0.25 * hr[2] + 0.75 * hd[2], rtol=1e-6)
    er = np.array([[1.0, 1.0], [5.0, 5.0]])
    ed = np.array([[2.0, 2.0], [1.0, 1.0]])
    np.testing.assert_array_equal(oracle_scores(er, ed), [1.0, 0.0])
    # the per-joint oracle: each joint from its better branch, so its error is the smaller one
    # per joint (by hand: a loop), never above the per-crop oracle's
    xr, xd = rng.normal(size=(5, 14, 2)), rng.normal(size=(5, 14, 2))
    gt = rng.normal(size=(5, 14, 2))
    e_r, e_d = np.linalg.norm(xr - gt, axis=-1), np.linalg.norm(xd - gt, axis=-1)
    got = joint_oracle(xr, xd, e_r, e_d)
    for n in range(5):
        for k in range(14):
            np.testing.assert_array_equal(got[n, k], xr[n, k] if e_r[n, k] < e_d[n, k] else xd[n, k])
    per_crop = np.where(oracle_scores(e_r, e_d)[:, None] > 0.5, e_r, e_d)
    assert np.linalg.norm(got - gt, axis=-1).mean() <= per_crop.mean()
    with pytest.raises(ValueError, match=r"joint_oracle: expected keypoints \[N, K, 2\] twice"):
        joint_oracle(xr, xd[:, :13], e_r, e_d)
    # a NaN error would compare as "RGB not lower" and pick depth without a word: refused by both oracles
    e_nan = e_r.copy()
    e_nan[2, 3] = np.nan
    with pytest.raises(ValueError, match=r"joint_oracle: the branches' errors must be finite.*got 1 NaN"):
        joint_oracle(xr, xd, e_nan, e_d)
    with pytest.raises(ValueError, match=r"oracle_scores: the branches' errors must be finite.*got 1 NaN"):
        oracle_scores(e_d, e_nan)
    with pytest.raises(ValueError, match=r"oracle_scores: expected errors \[N, K\] twice"):
        oracle_scores(e_r, e_d[:1])  # [1, K] would broadcast against [N, K] without a word


def test_keypoint_table_against_numpy_means():
    rng = np.random.default_rng(1)
    e = rng.uniform(0, 10, size=(9, 14))
    e[0, 3] = np.nan  # a joint of unknown depth (cm)
    hits = (rng.uniform(size=(9, 14)) > 0.3).astype(np.float32)
    cover = np.array([0, 0, 0, 2, 2, 2, 2, 0, 0])
    t = keypoint_table({"X": e}, {"X": hits}, cover)["X"]
    np.testing.assert_allclose(t["mpjpe"]["all"], np.nanmean(e))
    np.testing.assert_allclose(t["mpjpe"]["uncover"], np.nanmean(e[cover == 0]))
    np.testing.assert_allclose(t["mpjpe"]["cover2"], np.mean(e[cover == 2]))
    assert "cover1" not in t["mpjpe"]  # no cover1 example
    np.testing.assert_allclose(t["pck"]["cover2"], hits[cover == 2].mean())
    assert list(t["pck_joint"]) == list(JOINT_NAMES)
    np.testing.assert_allclose(t["pck_joint"]["Head_top"], hits[:, 13].mean())
    # evaluate --visible-only: joints not flagged visible are NaN in errors and hits, and left out
    vis = rng.uniform(size=(9, 14)) > 0.25
    ev, hv = np.where(vis, e, np.nan), np.where(vis, hits, np.nan)
    t = keypoint_table({"X": ev}, {"X": hv}, cover)["X"]
    keep = vis & ~np.isnan(e)
    np.testing.assert_allclose(t["mpjpe"]["all"], e[keep].mean())
    np.testing.assert_allclose(t["pck"]["all"], hits[vis].mean())
    np.testing.assert_allclose(t["pck"]["cover2"], hits[vis & (cover == 2)[:, None]].mean())
    np.testing.assert_allclose(t["pck_joint"]["R_Knee"], hits[vis[:, 1], 1].mean())


def test_helpers_reject_bad_input():
    with pytest.raises(ValueError, match=r"one shape \[N, K\]"):
        pixels_to_cm(np.ones((2, 14)), np.ones((2, 13)), 368.0)
    with pytest.raises(ValueError, match="focal length must be > 0"):
        pixels_to_cm(np.ones((2, 14)), np.ones((2, 14)), 0.0)
    h = np.zeros((3, 4, 4, 14))
    with pytest.raises(ValueError, match=r"score \[N\]"):
        fuse(h, h, np.ones(2))
    with pytest.raises(ValueError, match=r"heatmaps \[N, h, h, K\] twice"):
        fuse(h, h[..., :13], np.ones(3))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        fuse(h, h, np.array([0.5, np.nan, 0.2]))


def test_mesh_picture_cameras_against_the_crop_maps():
    """evaluate.py's cameras for the mesh pictures, against the maps written out step by step:
    a depth-camera point through K and the crop convention p = (x - x0) * S / side - 0.5,
    and a pelvis-relative point through the weak perspective s * (X_xy + t) on the pairs'
    h-px crop, back to the frame, then into the depth crop."""
    from patient_jax.evaluate import paper as ev
    from patient_jax.geometry.camera import crop_K

    rs = np.random.default_rng(0)
    K = np.array([[367.8, 0, 208.1], [0, 367.8, 259.7], [0, 0, 1]])
    box, S = np.array([120.0, 80.0, 300.0]), 64
    X = rs.normal(0, 0.3, (20, 3)) + [0, 0, 2.2]
    uv = X[:, :2] / X[:, 2:] * 367.8 + [208.1, 259.7]
    want = (uv - box[:2]) * S / box[2] - 0.5
    p = X @ crop_K(K, box, S).T
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], want, atol=1e-9)

    cam, h, pair_box = np.array([0.9, 0.05, -0.1]), 64, np.array([100.0, 60.0, 350.0])
    Xr = rs.normal(0, 0.3, (20, 3))
    hm = (cam[0] * (Xr[:, :2] + cam[1:]) + 1) / 2 * h - 0.5  # losses.weak_perspective, by hand
    frame = (hm + 0.5) * pair_box[2] / h + pair_box[:2]  # crop_heatmaps' map, inverted
    want = (frame - box[:2]) * S / box[2] - 0.5
    Kw, t = ev.weak_K(cam, pair_box, h, box, S, focal=1e8)
    q = (Xr + t) @ Kw.T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], want, atol=1e-4)


def test_choices_are_swept_on_validation_subjects_only(tmp_path):
    from patient_jax.evaluate.tuning import run_sweep, sweep

    for bad in ([91], [81, 95], [5], []):
        with pytest.raises(ValueError, match="validation subjects"):
            run_sweep(tmp_path, "plane_below", [0.3], subjects=bad)
    with pytest.raises(ValueError, match="not a PredictConfig field"):
        sweep(None, [], "no_such_field", [1.0])
    with pytest.raises(ValueError, match="PredictParams"):
        sweep(None, [], "plane_below", [0.3])
    from patient_jax.infer.types import PredictConfig, PredictParams

    params = PredictParams(rgb=None, depth=None, fusion=None, regressor=None, body=None, config=PredictConfig())
    with pytest.raises(ValueError, match="passes takes whole numbers"):
        sweep(params, [], "passes", [1.0, 1.5])
    assert sweep(params, [], "passes", []) == []
    assert not (tmp_path / "slp").exists()  # refused before rendering anything


def test_choose_keeps_the_current_value_within_the_tie_and_only_eligible_values():
    from patient_jax.evaluate.tuning import choose

    err = {0.0: 6.4, 4.0: 6.3, 20.0: 6.2, 100.0: 6.1}
    assert choose(err, 0.0, 0.5) == (100.0, 0.0)  # within the tie: kept
    assert choose(err, 0.0, 0.2) == (100.0, 100.0)  # beaten by more than the tie
    # the current value not eligible: the first eligible within the tie of the lowest eligible
    assert choose(err, 0.0, 0.5, {20.0, 100.0}) == (100.0, 20.0)
    assert choose(err, 0.0, 0.05, {20.0, 100.0}) == (100.0, 100.0)
    assert choose(err, 20.0, 0.5, {20.0, 100.0}) == (100.0, 20.0)
    # none eligible: every value is
    assert choose(err, 0.0, 0.5, set()) == (100.0, 0.0)
    assert choose({1: 5.0, 2: 4.0}, 1, 0.1, {1}) == (1, 1)  # the lowest reported among the eligible


def test_score_by_cover_counts_where_the_learned_score_picks_the_better_branch():
    from patient_jax.evaluate.paper import score_by_cover

    # four crops, two joints: RGB better on crops 0 and 2 (lower mean error); the score says RGB
    # (> 0.5) on crops 0 and 1; covers 0, 0, 1, 1
    err_rgb = np.array([[1.0, 1.0], [5.0, 5.0], [1.0, 2.0], [4.0, 4.0]])
    err_d = np.array([[2.0, 2.0], [1.0, 1.0], [3.0, 3.0], [1.0, 1.0]])
    score = np.array([0.9, 0.6, 0.2, 0.1])
    got = score_by_cover(score, err_rgb, err_d, np.array([0, 0, 1, 1]))
    assert set(got) == {"all", "uncover", "cover1"}
    assert got["all"] == {"crops": 4, "rgb_better": 0.5, "mean_score": pytest.approx(0.45), "picks_better": 0.5}
    assert got["uncover"] == {"crops": 2, "rgb_better": 0.5, "mean_score": pytest.approx(0.75), "picks_better": 0.5}
    assert got["cover1"]["picks_better"] == 0.5 and got["cover1"]["rgb_better"] == 0.5


def test_crop_heatmaps_against_numpy_gaussians_with_amplitudes():
    """Table 2B's regressor input: the pairs' crop around the keypoints (padding x the longest
    side, centred), Gaussians of the pairs' width there scaled by each keypoint's amplitude,
    against a numpy drawing; bad amplitudes are refused."""
    from data_synth.pairs import PairConfig
    from patient_jax.evaluate.meshes import crop_heatmaps

    rs = np.random.default_rng(3)
    cfg = PairConfig(heatmap_size=32)
    kp = rs.uniform(50, 250, (3, 14, 2)).astype(np.float32)
    amp = rs.uniform(0.2, 1.0, (3, 14)).astype(np.float32)
    hm, box = crop_heatmaps(kp, cfg, amplitude=amp)
    g = np.arange(32.0)
    for n in range(3):
        lo, hi = kp[n].min(0), kp[n].max(0)
        side = cfg.crop_padding * (hi - lo).max()
        x0 = (lo + hi) / 2 - side / 2
        np.testing.assert_allclose(box[n], [*x0, side], rtol=1e-5)
        c = (kp[n] - x0) * 32 / side - 0.5
        want = np.exp(-0.5 * ((g[None, :, None] - c[:, 0]) ** 2 + (g[:, None, None] - c[:, 1]) ** 2) / cfg.sigma ** 2)
        np.testing.assert_allclose(hm[n], want * amp[n], atol=1e-5)
    plain, _ = crop_heatmaps(kp, cfg)
    np.testing.assert_allclose(plain.max((1, 2)), 1.0, atol=0.05)  # amplitude 1 without them
    with pytest.raises(ValueError, match=r"amplitude \[N, K\] = \(3, 14\), got \(3, 13\)"):
        crop_heatmaps(kp, cfg, amplitude=amp[:, :13])
    for bad in (0.0, 1.5, np.nan):
        with pytest.raises(ValueError, match=r"amplitudes must be in \(0, 1\]"):
            crop_heatmaps(kp, cfg, amplitude=np.full((3, 14), bad))


def _t3_row(run, frac, n, seed, px, flip=0.5):
    views = None if n == 0 else {"flip_prob": flip, "crop_scale_min": 0.2}
    return {"run": run, "label_fraction": frac, "unlabeled_frames": n, "views": views, "seed": seed,
            "mpjpe_px": {"all": px}}


def test_table3_seeds_pairs_each_start_with_scratch_on_the_same_draws():
    from patient_jax.evaluate.paper import table3_seeds

    rows = [_t3_row("s0", 0.01, 0, 0, 28.0), _t3_row("s1", 0.01, 0, 1, 23.0), _t3_row("s2", 0.01, 0, 2, 26.0),
            _t3_row("b0", 0.01, 2880, 0, 29.5), _t3_row("b1", 0.01, 2880, 1, 22.0),
            _t3_row("b2", 0.01, 2880, 2, 25.0),
            _t3_row("k0", 0.01, 2880, 0, 27.0, flip=0.0),  # one draw only: left out
            _t3_row("t0", 0.1, 0, 0, 11.0), _t3_row("t1", 0.1, 360, 0, 10.0)]  # one draw at 10%
    seeds = table3_seeds(rows)
    assert [(e["label_fraction"], e["unlabeled_frames"]) for e in seeds] == [(0.01, 0), (0.01, 2880)]
    scratch, big = seeds
    assert scratch["seeds"] == [0, 1, 2] and scratch["mpjpe_px"] == [28.0, 23.0, 26.0]
    assert scratch["mean_px"] == pytest.approx(25.666666, abs=1e-5)
    m = 77 / 3
    assert scratch["sd_px"] == pytest.approx(np.sqrt(((28 - m) ** 2 + (23 - m) ** 2 + (26 - m) ** 2) / 2))
    assert scratch["minus_scratch_px"] is None
    assert big["minus_scratch_px"] == pytest.approx([1.5, -1.0, -1.0]) and big["better_than_scratch"] == 2
    # a start on draws scratch lacks (scratch on draws 0 and 1 only) is not paired
    unpaired = table3_seeds(rows[3:6] + rows[:2])
    assert [e["unlabeled_frames"] for e in unpaired] == [2880, 0] and unpaired[0]["minus_scratch_px"] is None
    # two runs of one start on one draw: a clear error naming both
    with pytest.raises(ValueError, match="s0 and s0b"):
        table3_seeds(rows + [_t3_row("s0b", 0.01, 0, 0, 27.0)])


def _t3_full(run, frac, n, seed, px, steps=1500, probe=None):
    r = _t3_row(run, frac, n, seed, px)
    covers = {"uncover": px - 1, "cover1": px, "cover2": px + 1}
    r.update(labelled_crops=14 if frac == 0.01 else 144, steps=steps, mpjpe_px={"all": px, **covers},
             pck03={"all": 0.5, "uncover": 0.5, "cover1": 0.5, "cover2": 0.5}, probe_mpjpe_px=probe,
             probe_baselines=None if probe is None else {"random_init": 25.9, "input": 25.2})
    return r


def test_merge_table3_joins_the_parts_and_pairs_their_draws(tmp_path):
    """Table 3 from two parts' table3.json files (scratch in one, the backbone in the other): the
    rows of both in Table 3's order, the backbone paired with scratch across the files (the
    differences by hand), the Markdown with every row and the paired line; bad files refused."""
    import json

    from patient_jax.evaluate.paper import main, merge_table3

    tag = "synthetic SLP, rendered by patient-jax synth-slp"
    a = [_t3_full("scarce_1_0", 0.01, 0, 0, 24.0), _t3_full("scarce_1_0_seed1", 0.01, 0, 1, 22.5),
         _t3_full("scarce_10_0", 0.1, 0, 0, 8.8, steps=3000)]
    b = [_t3_full("scarce_1_2880_seed1", 0.01, 2880, 1, 21.5, probe=24.0),
         _t3_full("scarce_1_2880", 0.01, 2880, 0, 25.0, probe=24.0)]
    fa, fb = tmp_path / "a.json", tmp_path / "b.json"
    fa.write_text(json.dumps({"data": tag, "rows": a, "seeds": []}))
    fb.write_text(json.dumps({"data": tag, "rows": b, "seeds": []}))
    t3, got_tag = merge_table3([fa, fb])
    assert got_tag == tag
    assert [r["run"] for r in t3["rows"]] == ["scarce_10_0", "scarce_1_0", "scarce_1_0_seed1", "scarce_1_2880",
                                              "scarce_1_2880_seed1"]
    scratch, big = t3["seeds"]
    assert scratch["mean_px"] == pytest.approx(23.25) and scratch["sd_px"] == pytest.approx(1.5 / np.sqrt(2))
    assert big["minus_scratch_px"] == pytest.approx([1.0, -1.0]) and big["better_than_scratch"] == 1
    out = tmp_path / "merged"
    assert main(["--merge-table3", str(fa), str(fb), "--out", str(out)]) == 0
    md = (out / "table3.md").read_text()
    assert tag in md and "## 1% of the labels: 14 crops, 1500 steps" in md and "3000 steps" in md
    assert "| 2880 | mirrored 0.5, 20-100% crops | 1 | 21.50 | 20.50 | 21.50 | 22.50 | 50.0 | 24.00 |" in md
    assert ("0.00 px above scratch on average (this start minus scratch, per draw: +1.00, -1.00), below it on 1 "
            "of 2") in md
    assert json.loads((out / "table3.json").read_text())["rows"] == t3["rows"]

    def refused(rows_b, match, data=tag, err=ValueError):
        fb.write_text(json.dumps({"data": data, "rows": rows_b}))
        with pytest.raises(err, match=match):
            merge_table3([fa, fb])

    refused(b + [_t3_full("scarce_1_0", 0.01, 0, 2, 23.0)], r"run scarce_1_0 is in both .*a\.json and .*b\.json")
    refused(b, r"on different data: .*a\.json: synthetic .*b\.json: SLP at /x", data="SLP at /x")
    refused([_t3_full("scarce_1_2880", 0.01, 2880, 0, 25.0, steps=500)],
            r"at 1% of the labels the rows differ in \(steps, labelled crops\): scarce_1_0 \(1500, 14\), "
            r"scarce_1_2880 \(500, 14\)")
    bad = _t3_full("scarce_1_2880", 0.01, 2880, 0, 25.0)
    del bad["pck03"]
    refused([bad], r"a row of .*b\.json lacks \['pck03'\]")
    bad = _t3_full("scarce_1_2880", 0.01, 2880, 0, 25.0)
    bad["mpjpe_px"] = {"all": "25"}
    refused([bad], r"row scarce_1_2880 of .*b\.json: mpjpe_px must map 'all' and each cover to a finite number")
    bad["mpjpe_px"] = {"all": float("nan"), "uncover": 1.0, "cover1": 1.0, "cover2": 1.0}
    refused([bad], r"row scarce_1_2880 of .*b\.json: mpjpe_px must map 'all' and each cover to a finite number")
    bad = _t3_full("scarce_1_2880", 0.01, 2880, 0, 25.0)
    del bad["mpjpe_px"]["cover2"]
    refused([bad], r"row scarce_1_2880 of .*b\.json has the covers \['all', 'cover1', 'uncover'\]")
    # two runs of one start on one draw, across the files
    refused([_t3_full("scarce_1_0_again", 0.01, 0, 0, 23.0)], "scarce_1_0 and scarce_1_0_again")
    fb.write_text("{not json")
    with pytest.raises(ValueError, match=r"b\.json is not JSON"):
        merge_table3([fa, fb])
    fb.write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match=r"b\.json is not a table3\.json: expected an object with 'data'"):
        merge_table3([fa, fb])
    with pytest.raises(FileNotFoundError, match=r"no file .*missing\.json"):
        merge_table3([fa, tmp_path / "missing.json"])
    # the command line reports it and exits 2
    assert main(["--merge-table3", str(fa), str(tmp_path / "missing.json"), "--out", str(out)]) == 2
