"""The four experiment scripts end to end on a tiny rendered SLP tree: each `smoke` config
runs through its script's `main` and writes metrics.jsonl, curves.png and checkpoints;
over 200 steps on a fixed tiny dataset each loss falls; errors are clear."""

import contextlib
import importlib.util
import io
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import smpl
from data_synth import scene as S
from data_synth.slp import write_slp

EXP = Path(__file__).resolve().parent.parent / "experiments"


def script(name):
    spec = importlib.util.spec_from_file_location(f"exp_{name}", EXP / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def slp_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("slp")
    # two training subjects and one test subject (danaLab 91-102 is the test split)
    write_slp(root, smpl.load("open"), [1, 91], frames=2, seed=3, cfg=S.SceneConfig(), batch=2, progress=False)
    return root


@pytest.fixture(scope="module")
def small_body(tmp_path_factory):
    from smpl.testing import random_model

    return str(smpl.save_npz(random_model(seed=5, num_vertices=400), tmp_path_factory.mktemp("body") / "b.npz"))


def rows(workdir):
    return [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


def check_run(workdir, steps, eval_keys=()):
    workdir = Path(workdir)
    r = rows(workdir)
    assert [x["step"] for x in r] == list(range(1, steps + 1))
    for x in r:
        for k in ("loss", "lr", "examples_per_s", "epoch", "example"):
            assert k in x
    assert (workdir / "curves.png").stat().st_size > 1000
    assert (workdir / "config.json").is_file() and (workdir / "summary.json").is_file()
    assert str(steps) in {p.name for p in (workdir / "checkpoints" / "last").iterdir()}
    ev = [x for x in r if any(k.startswith("eval/") for k in x)]
    assert ev, "no eval line"
    for k in eval_keys:
        assert np.isfinite(ev[-1][f"eval/{k}"])
    loss = np.array([x["loss"] for x in r])
    return loss


def falls(loss, factor):
    head, tail = loss[:10].mean(), loss[-10:].mean()
    assert tail < head - factor * abs(head), (head, tail)


LONG = ["--set", "steps=200", "--set", "checkpoint_every=100", "--set", "eval_every=100", "--no-progress"]


@pytest.fixture(scope="module")
def ssl_run(slp_root, tmp_path_factory):
    wd = tmp_path_factory.mktemp("ssl")
    assert script("pretrain_simsiam").main(["--config", "smoke", "--workdir", str(wd), "--set",
                                            f"data_root={slp_root}", *LONG, "--set", "lr=0.05"]) == 0
    return wd


@pytest.fixture(scope="module")
def keypoint_runs(slp_root, ssl_run, tmp_path_factory):
    """A depth detector started from the SimSiam backbone, and an RGB detector."""
    mod = script("train_keypoints")
    out, logs = {}, {}
    for modality in ("depth", "rgb"):
        wd = tmp_path_factory.mktemp(f"kp_{modality}")
        # the RGB detector only feeds the fusion test: a short run (one modality shows the loss falling)
        extra = ["--set", f"init={ssl_run}"] if modality == "depth" else ["--set", "steps=20", "--set",
                                                                           "checkpoint_every=10",
                                                                           "--set", "eval_every=10"]
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert mod.main(["--config", "smoke", "--workdir", str(wd), "--set", f"data_root={slp_root}",
                             "--set", f"modality={modality}", *LONG, *extra]) == 0
        out[modality], logs[modality] = wd, err.getvalue()
    return out, logs


def test_train_keypoints_smoke_writes_its_outputs_and_the_loss_falls(keypoint_runs):
    runs, _ = keypoint_runs
    for modality, wd in runs.items():
        n = 200 if modality == "depth" else 20
        loss = check_run(wd, n, ("mpjpe_px", "pck03", "mpjpe_px/uncover", "mpjpe_px/cover2"))
        if modality == "depth":
            falls(loss, 0.5)
        assert (wd / "checkpoints" / "best").is_dir()
        assert json.loads((wd / "config.json").read_text())["modality"] == modality


def test_simsiam_smoke_and_its_backbone_in_the_depth_detector(ssl_run, keypoint_runs):
    wd = ssl_run
    r = rows(wd)
    assert [x["step"] for x in r] == list(range(1, 201))
    falls(np.array([x["loss"] for x in r]), 0.3)
    assert all(0 <= x["z_std"] <= 1 for x in r)
    assert (wd / "backbone.npz").is_file() and (wd / "curves.png").stat().st_size > 1000
    assert str(200) in {p.name for p in (wd / "checkpoints" / "last").iterdir()}
    # train_keypoints --set init=<simsiam run> moved the backbone with transfer_params and printed the report
    log = keypoint_runs[1]["depth"]
    assert "init from" in log and "matched" in log and "missing" in log and "params/head" in log
    assert "initialised from another run" in log
    m = re.search(r"matched (\d+), shape mismatch (\d+)", log)
    assert m and int(m.group(1)) > 20 and int(m.group(2)) == 0


def test_train_fusion_smoke(keypoint_runs, tmp_path):
    keypoint_runs = keypoint_runs[0]
    mod = script("train_fusion")
    wd = tmp_path / "fusion"
    assert mod.main(["--config", "smoke", "--workdir", str(wd), "--set", f"rgb_run={keypoint_runs['rgb']}",
                     "--set", f"depth_run={keypoint_runs['depth']}", *LONG]) == 0
    loss = check_run(wd, 200, ("mpjpe_px", "rgb_mpjpe_px", "depth_mpjpe_px", "accuracy", "mpjpe_px/cover1"))
    falls(loss, 0.3)
    ev = rows(wd)[-1]
    # the fused error lies within the two branches' errors' range... or better (never worse than both)
    assert ev["eval/mpjpe_px"] <= max(ev["eval/rgb_mpjpe_px"], ev["eval/depth_mpjpe_px"]) + 1e-3
    # wrong detector for a branch: a clear error
    assert mod.main(["--config", "smoke", "--workdir", str(tmp_path / "bad"), "--set",
                     f"rgb_run={keypoint_runs['depth']}", "--set", f"depth_run={keypoint_runs['depth']}"]) == 2


def test_train_regressor_smoke(small_body, tmp_path):
    mod = script("train_regressor")
    wd = tmp_path / "reg"
    assert mod.main(["--config", "smoke", "--workdir", str(wd), "--set", f"body_model={small_body}", *LONG,
                     "--set", "fixed_pairs=32", "--set", "lr=2e-3"]) == 0
    loss = check_run(wd, 200, ("mpjpe_mm", "pa_mpjpe_mm", "pve_t_sc_mm"))
    falls(loss, 0.5)
    for k in ("vertices", "joints3d", "keypoints2d", "rotmat", "betas"):
        assert k in rows(wd)[-1]


def test_regressor_losses_against_numpy(small_model, small_arrays, rng):
    """Every term of the regressor's loss, the vertex term included, against a numpy SMPL."""
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from numpy_smpl import smpl_forward as numpy_forward
    from patient_jax.losses import regressor_losses, weak_perspective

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
    assert "smoke, cpu or paper" in capsys.readouterr().err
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
