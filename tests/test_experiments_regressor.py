"""The mesh regressor's experiment end to end (smoke config through its script, the loss
falls over 80 steps), every term of its loss against a numpy SMPL, and the experiment
scripts' errors."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

import smpl
from patient_jax.evaluate import meshes as evm
from patient_jax.infer.runs import load_regressor

from experiment_checks import LONG, LONG_STEPS, check_run, falls, rows, script


@pytest.fixture(scope="module")
def small_body(tmp_path_factory):
    from smpl.testing import random_model

    return str(smpl.save_npz(random_model(seed=5, num_vertices=400), tmp_path_factory.mktemp("body") / "b.npz"))


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_train_regressor_smoke(small_body, tmp_path):
    mod = script("train_regressor")
    wd = tmp_path / "reg"
    assert mod.main(["--config", "smoke", "--workdir", str(wd), "--set", f"body_model={small_body}", *LONG,
                     "--set", "fixed_pairs=32", "--set", "lr=2e-3"]) == 0
    loss = check_run(wd, LONG_STEPS, ("mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm"))
    falls(loss, 0.4)  # 80 steps: measured 48%
    for k in ("vertices", "joints3d", "keypoints2d", "rotmat", "betas"):
        assert k in rows(wd)[-1]

    # evaluate.py's Table 2B over this run, on hand-made test labels (synth.npz's layout)
    ev = script("evaluate")
    runs, data = tmp_path / "runs", tmp_path / "data"
    runs.mkdir()
    (runs / "regressor").symlink_to(wd)
    rs = np.random.default_rng(0)
    for subj in (91, 92):
        d = data / "danaLab" / f"{subj:05d}"
        d.mkdir(parents=True)
        np.savez(d / "synth.npz", keypoints3d=rs.normal(0, 0.3, (2, 14, 3)), depth_R=np.eye(3),
                 depth_t=np.array([0.0, 0.0, 2.0]), betas=rs.normal(size=10), pose=rs.normal(0, 0.2, (2, 24, 3)),
                 transl=rs.normal(0, 0.05, (2, 3)), depth_K=np.array([[367.8, 0, 208.1], [0, 367.8, 259.7],
                                                                      [0, 0, 1]]))
    n = 6
    a = {"subject": np.array([91, 91, 92, 92, 91, 92]), "frame": np.array([1, 2, 1, 2, 1, 2]),
         "cover": np.array([0, 1, 2, 0, 1, 2]), "joints_frame": rs.uniform(100, 300, (n, 14, 2)),
         "box": np.tile([[60.0, 100.0, 300.0]], (n, 1)), "rgb": rs.integers(0, 255, (n, 32, 32, 3), np.uint8),
         "depth": rs.uniform(1.8, 2.2, (n, 32, 32, 1)).astype(np.float32)}
    keep = {"danaLab": {"arrays": a, "xy": {m: a["joints_frame"] + rs.normal(0, 5, (n, 14, 2))
                                            for m in ("RGB", "D", "RGBD")},
                        "confidence": {m: rs.uniform(0.05, 0.6, (n, 14)).astype(np.float32)
                                       for m in ("RGB", "D", "RGBD")}}}
    mesh = ev.evaluate_meshes(runs, data, keep, batch=4)
    assert set(mesh["danaLab"]) == set(ev.MESH_INPUTS)
    for row in mesh["danaLab"].values():
        assert set(row) == {"mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm", "mean_shape_pve_t_sc_mm"}
        for v in row.values():
            assert set(v) == {"all", "uncover", "cover1", "cover2"} and all(np.isfinite(x) for x in v.values())
            assert v["all"] > 0
    ev.write_table2b(mesh, tmp_path, data)
    assert "| true keypoints |" in (tmp_path / "table2b.md").read_text()
    # a run trained on measured noise (conf_ref 0.4) is fed what predict draws: each Gaussian at
    # clip(confidence / 0.4, MIN_AMPLITUDE, 1), drawn here by numpy; the clean run's are 1
    from data_synth.pairs import MIN_AMPLITUDE

    amp_run = runs / "regressor_amp"
    shutil.copytree(wd, amp_run)
    np.savez(tmp_path / "errors.npz", error=np.zeros((4, 14, 2), np.float32),
             confidence=np.full((4, 14), 0.4, np.float32), conf_ref=np.float32(0.4))
    rc = json.loads((amp_run / "config.json").read_text())
    (amp_run / "config.json").write_text(json.dumps({**rc, "noise_from": str(tmp_path / "errors.npz")}))
    rc, body_r, pcfg, predict = load_regressor(amp_run)
    truth = evm.test_truth(data, "danaLab", a, body_r.num_betas)
    g = np.arange(pcfg.heatmap_size, dtype=np.float64)
    for method, ref in (("RGBD", 0.4), ("RGBD", 0.0)):
        kp = keep["danaLab"]["xy"][method]
        lo, hi = kp.min(1), kp.max(1)
        side = pcfg.crop_padding * (hi - lo).max(-1)
        c = (kp - ((lo + hi) / 2 - side[:, None] / 2)[:, None]) * (pcfg.heatmap_size / side)[:, None, None] - 0.5
        amp = np.clip(keep["danaLab"]["confidence"][method] / ref, MIN_AMPLITUDE, 1) if ref else np.ones((n, 14))
        inside = np.all((c >= -0.5) & (c < pcfg.heatmap_size - 0.5), -1)
        hm = np.exp(-0.5 * ((g[None, None, :, None] - c[:, None, None, :, 0]) ** 2
                            + (g[None, :, None, None] - c[:, None, None, :, 1]) ** 2) / pcfg.sigma ** 2)
        hm = (hm * (amp * inside)[:, None, None, :]).astype(np.float32)
        want, _ = ev.regressor_errors(predict, body_r, hm, truth["keypoints3d"], truth["betas"], batch=4)
        got = ev.evaluate_meshes(runs, data, keep, 4, "regressor_amp" if ref else "regressor", ("RGBD",))
        for metric in ("mpjpe_mm", "pa_mpjpe_mm"):
            assert abs(got["danaLab"]["RGBD"][metric]["all"] - want[metric].mean()) < 1e-3 * want[metric].mean()
    assert ev.evaluate_meshes(runs, data, keep, 4, "regressor_amp", ("RGBD",)) != \
        ev.evaluate_meshes(runs, data, keep, 4, "regressor", ("RGBD",))  # the same weights: only the amplitudes differ
    shutil.rmtree(amp_run)
    # the mesh picture: a row per cover (RGB, the true mesh, the predicted one), meshes drawn
    import cv2

    body = smpl.load(small_body)
    (pic,) = ev.write_mesh_pictures(keep, tmp_path, np.asarray(body.faces), body)
    img = cv2.imread(str(pic))
    assert img.shape == (3 * 32 * 3, 3 * 32 * 3, 3) and img.std() > 5
    # the regressor alone: held-out pairs (clean and augmented) and the test crops
    reg = ev.evaluate_regressor_alone(runs, data, keep, batch=4)
    assert list(reg) == ["regressor"]
    assert set(reg["regressor"]) == {"held-out pairs, clean heatmaps", "held-out pairs, augmented heatmaps",
                                     "danaLab test, true keypoints", "danaLab test, RGBD"}
    # the test crops' rows are Table 2B's, computed again
    assert reg["regressor"]["danaLab test, RGBD"] == mesh["danaLab"]["RGBD"]
    # every lab with 3D labels gets its rows (here simLab: the same subjects' files again)
    shutil.copytree(data / "danaLab", data / "simLab")
    both = ev.evaluate_regressor_alone(runs, data, {**keep, "simLab": keep["danaLab"]}, batch=4)["regressor"]
    assert list(both)[2:] == ["danaLab test, true keypoints", "danaLab test, RGBD", "simLab test, true keypoints",
                              "simLab test, RGBD"]
    assert both["simLab test, RGBD"] == both["danaLab test, RGBD"] == mesh["danaLab"]["RGBD"]
    shutil.rmtree(data / "simLab")
    # the clean held-out row is the run's own last evaluation (the same pairs, the last checkpoint)
    last = rows(wd)[-1]
    for m in ("mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm"):
        assert abs(reg["regressor"]["held-out pairs, clean heatmaps"][m]["all"] - last[f"eval/{m}"]) < 1e-2, m
    ev.write_regressor_table(reg, tmp_path, data)
    assert "| held-out pairs, clean heatmaps |" in (tmp_path / "regressor.md").read_text()
    # real SLP (no synth.npz: no 3D labels): the lab is skipped, not guessed
    real = tmp_path / "real"
    for subj in (91, 92):
        (real / "danaLab" / f"{subj:05d}").mkdir(parents=True)
    assert ev.evaluate_meshes(runs, real, keep, batch=4) == {}
    with pytest.raises(FileNotFoundError, match="no regressor run"):
        ev.evaluate_meshes(tmp_path / "none", data, keep)


def test_regressor_losses_against_numpy(small_model, small_arrays, rng):
    """Every term of the regressor's loss, the vertex term included, against a numpy SMPL."""
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from numpy_smpl import smpl_forward as numpy_forward
    from patient_jax.train.losses import regressor_losses, weak_perspective

    B = 3
    rot_p = Rotation.random(B * 24, random_state=1).as_matrix().reshape(B, 24, 3, 3).astype(np.float32)
    rot_t = Rotation.random(B * 24, random_state=2).as_matrix().reshape(B, 24, 3, 3).astype(np.float32)
    bp, bt = rng.normal(size=(B, 10)).astype(np.float32), rng.normal(size=(B, 10)).astype(np.float32)
    cam = np.array([[0.9, 0.01, -0.02]] * B, np.float32)
    kp2 = rng.uniform(0, 63, size=(B, 14, 2)).astype(np.float32)
    vis = (rng.uniform(size=(B, 14)) > 0.2).astype(np.float32)
    w = {"vertices": 1.0, "joints3d": 2.0, "keypoints2d": 0.5, "rotmat": 0.1, "betas": 0.01}
    total, terms = regressor_losses(small_model, {"rotmat": jnp.asarray(rot_p), "betas": jnp.asarray(bp),
                                                  "cam": jnp.asarray(cam)},
                                    {"rotmat": rot_t, "betas": bt, "keypoints2d": kp2, "visible": vis}, w, 64)
    vp, jp, vt, jt = [], [], [], []
    for i in range(B):
        v, j = numpy_forward(small_arrays, bp[i], Rotation.from_matrix(rot_p[i]).as_rotvec())
        vp.append(v - j[:1]), jp.append(j - j[:1])
        v, j = numpy_forward(small_arrays, bt[i], Rotation.from_matrix(rot_t[i]).as_rotvec())
        vt.append(v - j[:1]), jt.append(j - j[:1])
    vp, jp, vt, jt = map(np.stack, (vp, jp, vt, jt))
    np.testing.assert_allclose(terms["vertices"], np.mean(np.sum((vp - vt) ** 2, -1)), rtol=1e-4)
    np.testing.assert_allclose(terms["joints3d"], np.mean(np.sum((jp - jt) ** 2, -1)), rtol=1e-4)
    np.testing.assert_allclose(terms["rotmat"], np.mean((rot_p - rot_t) ** 2), rtol=1e-5)
    np.testing.assert_allclose(terms["betas"], np.mean((bp - bt) ** 2), rtol=1e-5)
    import smpl as S

    kp = np.asarray(S.keypoints(small_model, S.forward(small_model, bp, rot_p)))
    kp = kp - np.asarray(S.forward(small_model, bp, rot_p).joints)[:, :1]
    n = cam[:, None, :1] * (kp[..., :2] + cam[:, None, 1:])
    p2 = (n + 1) / 2 * 64 - 0.5
    np.testing.assert_allclose(np.asarray(weak_perspective(kp, cam, 64)), p2, rtol=1e-5, atol=1e-4)
    d2 = np.sum(((p2 - kp2) * 2 / 64) ** 2, -1)
    np.testing.assert_allclose(terms["keypoints2d"], np.sum(d2 * vis) / vis.sum(), rtol=1e-4)
    np.testing.assert_allclose(total, sum(w[k] * float(terms[k]) for k in w), rtol=1e-5)
    # the vertex-free fast path gives the same other terms
    w0 = {**w, "vertices": 0.0}
    _, t0 = regressor_losses(small_model, {"rotmat": jnp.asarray(rot_p), "betas": jnp.asarray(bp),
                                           "cam": jnp.asarray(cam)},
                             {"rotmat": rot_t, "betas": bt, "keypoints2d": kp2, "visible": vis}, w0, 64)
    for k in ("joints3d", "keypoints2d", "rotmat", "betas"):
        np.testing.assert_allclose(t0[k], terms[k], rtol=1e-4)
    assert float(t0["vertices"]) == 0.0


def test_errors_are_clear(tmp_path, capsys):
    kp = script("train_keypoints")
    assert kp.main(["--config", "smoke", "--workdir", str(tmp_path / "a"), "--set", f"data_root={tmp_path}/none"]) == 2
    err = capsys.readouterr().err
    assert "patient-jax synth-slp" in err and "real SLP" in err
    assert kp.main(["--config", "smoke", "--workdir", str(tmp_path / "a"), "--set", "modalty=rgb"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'modalty'" in err and "modality" in err and "data_root" in err
    assert kp.main(["--config", "huge", "--workdir", str(tmp_path / "a")]) == 2
    assert "smoke, cpu, shipped or paper" in capsys.readouterr().err
    assert kp.main(["--config", "smoke", "--workdir", str(tmp_path / "a"), "--set", "loss=l1"]) == 2
    assert "loss must be 'mse' or 'softmax'" in capsys.readouterr().err
    assert kp.main(["--config", "smoke", "--workdir", str(tmp_path / "a"), "--set", "modality=ir"]) == 2
    assert "modality must be 'rgb' or 'depth'" in capsys.readouterr().err
    ss = script("pretrain_simsiam")
    assert ss.main(["--config", "smoke", "--workdir", str(tmp_path / "b"), "--set", f"data_root={tmp_path}/x"]) == 2
    assert "patient-jax synth-slp" in capsys.readouterr().err
    fu = script("train_fusion")
    assert fu.main(["--config", "smoke", "--workdir", str(tmp_path / "c"), "--set", f"rgb_run={tmp_path}/no"]) == 2
    assert "train_keypoints.py" in capsys.readouterr().err
    for name in ("train_keypoints", "pretrain_simsiam", "train_fusion", "train_regressor"):
        mod = script(name)
        for v in ("smoke", "cpu", "paper"):
            assert mod.get_config(v).steps >= 1


def test_no_config_trains_or_chooses_on_the_test_split(capsys):
    """The splits are disjoint, and no task config names a test-split subject as training or
    validation data (every variant); a config that tries is refused, by the command line too."""
    from data_synth.slp_layout import SPLITS, split_subjects

    test = set(split_subjects("danaLab", "test"))
    train, val = set(split_subjects("danaLab", "train")), set(split_subjects("danaLab", "val"))
    assert not (train & val) and not (train & test) and not (val & test) and val == set(range(81, 91))
    assert set(SPLITS) >= {("danaLab", "train"), ("danaLab", "val"), ("danaLab", "test")}
    kp, fu = script("train_keypoints"), script("train_fusion")
    for v in ("smoke", "cpu", "shipped", "paper"):
        k = kp.get_config(v)
        for split in (k.train_split, k.eval_split):
            assert not set(split_subjects("danaLab", split)) & test, (v, split)
        f = fu.get_config(v)
        assert set(f.train_subjects) <= val and set(f.eval_subjects) <= val, v
        assert not set(f.train_subjects) & set(f.eval_subjects), v
    with pytest.raises(ValueError, match="test split is for the final figures"):
        dataclasses.replace(kp.get_config("smoke"), eval_split="test")
    with pytest.raises(ValueError, match="test split is for the final figures"):
        dataclasses.replace(fu.get_config("smoke"), eval_subjects=(95,))
    with pytest.raises(ValueError, match="share"):
        dataclasses.replace(fu.get_config("smoke"), train_subjects=(81, 82), eval_subjects=(82,))
    assert kp.main(["--config", "smoke", "--workdir", "/tmp/never", "--set", "eval_split=test"]) == 2
    assert "test split" in capsys.readouterr().err
