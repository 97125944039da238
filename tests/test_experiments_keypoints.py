"""The keypoint experiments end to end on a tiny rendered SLP tree, chained as in the paper:
SimSiam pretraining, the depth detector started from it and an RGB detector, then the
fusion classifier over both. Each `smoke` config runs through its script's `main` and
writes metrics.jsonl, curves.png and checkpoints; over 80 steps on a fixed tiny dataset
each loss falls."""

import contextlib
import dataclasses
import io
import json
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import smpl
from data_synth import scene as S
from data_synth.slp_layout import COVERS, subject_dir
from data_synth.slp import write_slp

from experiment_checks import LONG, LONG_STEPS, check_run, falls, rows, script


@pytest.fixture(scope="module")
def slp_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("slp")
    # a training subject, two validation subjects (the detectors' evaluation; the fusion score's
    # labels and its evaluation) and a test subject (danaLab 1-80, 81-90, 91-102)
    write_slp(root, smpl.load("open"), [1, 81, 82, 91], frames=2, seed=3, cfg=S.SceneConfig(), batch=2, progress=False,
              empty=True)
    return root


def test_split_frames_checks_the_folder_and_its_split(slp_root, tmp_path):
    from patient_jax.data.frames import split_frames

    # subjects 1 (train), 81 and 82 (val), 91 (test): neither split holds all of them
    with pytest.raises(ValueError, match=r"facing task data_root .* subjects \[81, 82, 91\] outside the train split"):
        split_frames(slp_root, "danaLab", "train", "facing task data_root")
    with pytest.raises(ValueError, match=r"subjects \[1, 91\] outside the val split"):
        split_frames(slp_root, "danaLab", "val", "val_root")
    with pytest.raises(FileNotFoundError, match=r"val_root: SLP: no danaLab/ folder under"):
        split_frames(tmp_path, "danaLab", "val", "val_root")
    (tmp_path / "danaLab").mkdir()
    with pytest.raises(FileNotFoundError, match=r"val_root: .*danaLab"):
        split_frames(tmp_path, "danaLab", "val", "val_root")
    val = tmp_path / "val"
    for subject in (81, 82):  # the validation subjects alone pass
        shutil.copytree(subject_dir(slp_root, "danaLab", subject), subject_dir(val, "danaLab", subject))
    rows = split_frames(val, "danaLab", "val", "val_root")
    # SimSiam's unlabeled frames come from the training split: a validation-only tree has none, and
    # the error says which split was read
    from patient_jax.data.pipeline import load_depth_frames

    with pytest.raises(FileNotFoundError, match=r"no depth frames under .* in danaLab's train split \(subjects 1-80\)"):
        load_depth_frames(val, None, (32, 26), progress=False)
    assert sorted({(r["subject"], r["frame"], r["cover"]) for r in rows}) == [
        (s, f, c) for s in (81, 82) for f in (1, 2) for c in range(3)]


@pytest.fixture(scope="module")
def ssl_run(slp_root, tmp_path_factory):
    wd = tmp_path_factory.mktemp("ssl")
    assert script("pretrain_simsiam").main(["--config", "smoke", "--workdir", str(wd), "--set",
                                            f"data_root={slp_root}", *LONG, "--set", "lr=0.05"]) == 0
    return wd


def test_simsiam_crops_are_the_detectors_training_crops(slp_root, tmp_path):
    """SimSiam's crops come from the detector's crop function with its context (the same
    arrays as the depth detector's training source), and the probe's bank, their centres, is
    what the detector's evaluation cuts (a context-1 CropCache, an independent path)."""
    from patient_jax.data.pipeline import CropCache, eval_inputs
    from patient_jax.train.config import apply_overrides

    ss, kp = script("pretrain_simsiam"), script("train_keypoints")
    jitter = tmp_path / "finder_errors.json"
    jitter.write_text(json.dumps({"jitter": {"shift_mean": [0, 0], "shift_std": [0.05, 0.05], "log_scale_mean": 0,
                                             "log_scale_std": 0.05}}))
    cfg = apply_overrides(ss.get_config("smoke"), [f"data_root={slp_root}"])
    kcfg = apply_overrides(kp.get_config("smoke"), [f"data_root={slp_root}", "modality=depth", f"crop_jitter={jitter}",
                                                    f"input_size={cfg.input_size}"])
    assert kcfg.crop_context == cfg.crop_context == 1.5
    crops, caches = ss.ssl_crops(cfg, tmp_path / "cache", progress=False)
    detector = kp.build_task(kcfg, tmp_path / "kp").data
    np.testing.assert_array_equal(crops, detector.images)
    assert crops.shape == (6, 48, 48, 2) and caches[0].spec["context"] == 1.5
    # the probe's bank: the nominal crops, as the detector's evaluation cuts them
    bank = ss.probe_sets(cfg, caches[0], tmp_path / "cache", progress=False)
    nominal = CropCache(slp_root, split="train", size=cfg.input_size, cache_dir=tmp_path / "cache", progress=False)
    want = eval_inputs(nominal, "depth", "table")
    assert np.mean(bank["bank"] == want) > 0.99  # nearest-neighbour sampling of the same grid
    assert abs(bank["bank"][..., 0].mean() - want[..., 0].mean()) < 1e-2
    assert abs(bank["bank"][..., 0].std() - want[..., 0].std()) < 1e-2
    np.testing.assert_allclose(bank["bank_joints"], nominal.arrays["joints"], atol=1e-3)
    assert bank["query"].shape == (12, 32, 32, 2)
    # a subset larger than what is on disk is refused, not clipped
    with pytest.raises(ValueError, match=r"num_frames=7 but .* hold 6 training crops"):
        ss.ssl_crops(apply_overrides(cfg, ["num_frames=7"]), tmp_path / "cache", progress=False)
    with pytest.raises(ValueError, match="even margin"):
        ss.ssl_crops(apply_overrides(cfg, ["crop_context=1.3"]), tmp_path / "cache", progress=False)


def test_simsiam_views_take_the_configs_flip_and_crop_ranges():
    """The views' augmentation is built from the config's fields (flip_prob 0: views that keep
    left and right), and a probability outside [0, 1] is refused when the config is made."""
    from patient_jax.train.config import apply_overrides

    ss = script("pretrain_simsiam")
    cfg = apply_overrides(ss.get_config("cpu"), ["flip_prob=0", "crop_scale_min=0.5", "scale_range=[0.97, 1.01]"])
    aug = ss.view_augmentation(cfg)
    assert (aug.flip_prob, aug.crop_scale, aug.scale_range, aug.out_size) == (0.0, (0.5, 1.0), (0.97, 1.01), (64, 64))
    assert ss.view_augmentation(ss.get_config("cpu")).flip_prob == 0.5  # the recorded runs' views
    with pytest.raises(ValueError, match=r"SimSiamConfig: the views' augmentation: .*flip_prob must be in \[0, 1\]"):
        apply_overrides(cfg, ["flip_prob=1.5"])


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
        n = LONG_STEPS if modality == "depth" else 20
        loss = check_run(wd, n, ("mpjpe_px", "pck03", "mpjpe_px/uncover", "mpjpe_px/cover2"))
        if modality == "depth":
            falls(loss, 0.5)
        assert (wd / "checkpoints" / "best").is_dir()
        assert json.loads((wd / "config.json").read_text())["modality"] == modality


def test_simsiam_smoke_and_its_backbone_in_the_depth_detector(ssl_run, keypoint_runs):
    wd = ssl_run
    r = rows(wd)
    assert [x["step"] for x in r] == list(range(1, LONG_STEPS + 1))
    falls(np.array([x["loss"] for x in r]), 0.3)
    assert all(0 <= x["z_std"] <= 1 for x in r)
    # the k-NN probe on the validation crops, every eval_every steps, and probe.json beside its baselines
    ev = [x for x in r if "eval/knn_mpjpe_px" in x]
    assert [x["step"] for x in ev] == [40, 80] and all(0 <= x["eval/knn_pck03"] <= 1 for x in ev)
    probe = json.loads((wd / "probe.json").read_text())
    assert probe["bank_crops"] == 6 and probe["validation_crops"] == 12 and probe["pretrain_crops"] == 6
    assert probe["backbone"]["mpjpe_px"]["all"] == pytest.approx(ev[-1]["eval/knn_mpjpe_px"], rel=1e-5)
    assert set(probe) >= {"random_init", "input"} and set(probe["input"]["mpjpe_px"]) == {"all", *COVERS}
    for name in ("backbone", "random_init"):  # how far its features ignore a mirror, beside the random init's
        assert set(probe[name]["flip_similarity"]) == {"flip", "other"}
        assert all(-1 <= v <= 1 for v in probe[name]["flip_similarity"].values())
    assert (wd / "backbone.npz").is_file() and (wd / "curves.png").stat().st_size > 1000
    assert str(LONG_STEPS) in {p.name for p in (wd / "checkpoints" / "last").iterdir()}
    # train_keypoints --set init=<simsiam run> moved the backbone with transfer_params and printed the report
    log = keypoint_runs[1]["depth"]
    assert "init from" in log and "matched" in log and "missing" in log and "params/head" in log
    assert "initialised from another run" in log
    m = re.search(r"matched (\d+), shape mismatch (\d+)", log)
    assert m and int(m.group(1)) > 20 and int(m.group(2)) == 0


@pytest.fixture(scope="module")
def fusion_run(keypoint_runs, tmp_path_factory):
    keypoint_runs = keypoint_runs[0]
    wd = tmp_path_factory.mktemp("fusion")
    assert script("train_fusion").main(["--config", "smoke", "--workdir", str(wd), "--set",
                                        f"rgb_run={keypoint_runs['rgb']}", "--set",
                                        f"depth_run={keypoint_runs['depth']}", *LONG]) == 0
    return wd


@pytest.fixture(scope="module")
def regressor_run(keypoint_runs, fusion_run, slp_root, tmp_path_factory):
    """The detectors' fused errors on the validation frames (`measure_detectors`) and a smoke
    regressor (on a small random body) trained with them as its input noise: one regressor run
    for the bundle tests and the noise test. Returns `(run, detector_errors.npz, body.npz, runs)`."""
    from smpl.testing import random_model

    from patient_jax.evaluate.detector_errors import measure_detectors

    tmp = tmp_path_factory.mktemp("regressor")
    runs = tmp / "runs"
    runs.mkdir()
    for name, target in (("rgb", keypoint_runs[0]["rgb"]), ("depth", keypoint_runs[0]["depth"]),
                         ("fusion", fusion_run)):
        (runs / name).symlink_to(target)
    npz = measure_detectors(runs, slp_root, tmp / "errors", subjects=[81, 82], progress=False)
    body = smpl.save_npz(random_model(seed=5, num_vertices=400), tmp / "body.npz")
    reg = tmp / "reg"
    assert script("train_regressor").main(["--config", "smoke", "--workdir", str(reg), "--set", f"body_model={body}",
                                           "--set", f"noise_from={npz}", "--set", "steps=4", "--set",
                                           "checkpoint_every=4", "--set", "eval_every=4"]) == 0
    return reg, npz, body, runs


def test_train_fusion_smoke(keypoint_runs, fusion_run, tmp_path):
    keypoint_runs = keypoint_runs[0]
    mod = script("train_fusion")
    wd = fusion_run
    loss = check_run(wd, LONG_STEPS, ("mpjpe_px", "rgb_mpjpe_px", "depth_mpjpe_px", "accuracy", "mpjpe_px/cover1"))
    falls(loss, 0.3)
    ev = rows(wd)[-1]
    # the fused error lies within the two branches' errors' range... or better (never worse than both)
    assert ev["eval/mpjpe_px"] <= max(ev["eval/rgb_mpjpe_px"], ev["eval/depth_mpjpe_px"]) + 1e-3
    # wrong detector for a branch: a clear error
    assert mod.main(["--config", "smoke", "--workdir", str(tmp_path / "bad"), "--set",
                     f"rgb_run={keypoint_runs['depth']}", "--set", f"depth_run={keypoint_runs['depth']}"]) == 2

    # evaluate.py over the three runs: every table written, shaped like the paper's, finite
    runs = tmp_path / "runs"
    runs.mkdir()
    for name, target in (("rgb", keypoint_runs["rgb"]), ("depth", keypoint_runs["depth"]), ("fusion", wd)):
        (runs / name).symlink_to(target)
    (runs / "table3").mkdir()  # Table 3: a fine-tune from a SimSiam backbone (the depth run is one)
    (runs / "table3" / "scarce_ssl").symlink_to(keypoint_runs["depth"])
    slp_root = json.loads((Path(keypoint_runs["depth"]) / "config.json").read_text())["data_root"]
    ev = script("evaluate")
    out = tmp_path / "eval"
    assert ev.main(["--runs", str(runs), "--data", slp_root, "--out", str(out)]) == 0
    t1 = json.loads((out / "table1_2a.json").read_text())
    assert t1["data"].startswith("synthetic")
    res = t1["results"]["danaLab"]
    assert set(res["px"]) == set(ev.METHODS) and res["examples"] == 2 * 3
    for unit in ("px", "cm"):
        for m in ev.METHODS:
            assert set(res[unit][m]["mpjpe"]) == {"all", "uncover", "cover1", "cover2"}
            assert all(np.isfinite(v) for v in res[unit][m]["mpjpe"].values())
    # the oracle is the upper bound of the rule: never worse than either branch, per example
    px = res["px"]
    assert px["RGBD oracle"]["mpjpe"]["all"] <= min(px["RGB"]["mpjpe"]["all"], px["D"]["mpjpe"]["all"]) + 1e-6
    # the per-joint oracle bounds the per-crop one, under every cover
    for c, v in px["RGBD per-joint oracle"]["mpjpe"].items():
        assert v <= px["RGBD oracle"]["mpjpe"][c] + 1e-6, c
    assert 0 <= res["rgb_better_joints"] <= 1
    # cm against px: the same errors scaled by z / f (about 2 m / 368 px here)
    ratio = res["cm"]["RGB"]["mpjpe"]["all"] / px["RGB"]["mpjpe"]["all"]
    assert 0.3 < ratio < 0.9, ratio
    t4 = json.loads((out / "table4.json").read_text())["pck03_percent"]["danaLab"]
    assert set(t4) == {"RGB", "D", "RGBD"} and len(t4["RGBD"]) == 13
    assert all(0 <= v <= 100 for row in t4.values() for v in row.values())
    md = (out / "table1_2a.md").read_text()
    assert "RGBD oracle" in md and "synthetic" in md and "| RGB |" in (out / "table4.md").read_text()
    import cv2

    for name in ("overlays_danaLab.png", "worst8_danaLab.png", "score_hist_danaLab.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.std() > 5, name  # a picture, not a blank
    assert cv2.imread(str(out / "overlays_danaLab.png")).shape[0] == 3 * 3 * 32  # a row per cover, crops x 3
    # Table 3's row: the SimSiam run read every training depth frame on disk (2 frames x 3
    # covers of subject 1: fewer than its num_frames), the fine-tune every training crop
    train_frames = len(list((Path(slp_root) / "danaLab" / "00001" / "depth").glob("*/*.png")))
    assert train_frames == 6
    t3 = json.loads((out / "table3.json").read_text())
    assert t3["data"].startswith("synthetic") and len(t3["rows"]) == 1
    row = t3["rows"][0]
    assert row["unlabeled_frames"] == train_frames and row["labelled_crops"] == train_frames
    # the same detector as the depth branch of Table 1, on the same crops: the same error
    assert abs(row["mpjpe_px"]["all"] - px["D"]["mpjpe"]["all"]) < 1e-3
    assert set(row["mpjpe_px"]) == {"all", "uncover", "cover1", "cover2"} and 0 <= row["pck03"]["all"] <= 1
    assert "| 6 | mirrored 0.5, 50-100% crops |" in (out / "table3.md").read_text()
    assert "PCK@0.3 (14 joints)" in (out / "table3.md").read_text()
    # the backbone's k-NN probe beside its row, from the SimSiam run's probe.json
    ssl = json.loads((Path(keypoint_runs["depth"]) / "config.json").read_text())["init"]
    probe = json.loads((Path(ssl) / "probe.json").read_text())
    ssl_cfg = json.loads((Path(ssl) / "config.json").read_text())  # the smoke config's views
    assert row["views"] == {"flip_prob": ssl_cfg["flip_prob"], "crop_scale_min": ssl_cfg["crop_scale_min"]} == {
        "flip_prob": 0.5, "crop_scale_min": 0.5}
    assert row["probe_mpjpe_px"] == pytest.approx(probe["backbone"]["mpjpe_px"]["all"])
    assert row["probe_baselines"]["input"] == pytest.approx(probe["input"]["mpjpe_px"]["all"])
    # the learned score against the better branch, per cover, in Table 1's file
    sc = res["score_by_cover"]
    assert set(sc) == {"all", *COVERS} and sc["all"]["crops"] == 6 and 0 <= sc["all"]["picks_better"] <= 1
    assert "picks the better branch" in md and "mean (12)" in (out / "table4.md").read_text()
    # Table 3 alone needs only the table3/ runs
    only = tmp_path / "eval_t3"
    (tmp_path / "runs_t3").mkdir()
    (tmp_path / "runs_t3" / "table3").symlink_to(runs / "table3")
    assert ev.main(["--runs", str(tmp_path / "runs_t3"), "--data", slp_root, "--out", str(only), "--only",
                    "table3"]) == 0
    assert json.loads((only / "table3.json").read_text())["rows"][0]["mpjpe_px"] == row["mpjpe_px"]
    assert not (only / "table1_2a.md").exists()
    # without detector runs, the default (both parts) evaluates Table 3 alone: a reproduce.py part
    both = tmp_path / "eval_t3_both"
    assert ev.main(["--runs", str(tmp_path / "runs_t3"), "--data", slp_root, "--out", str(both)]) == 0
    assert json.loads((both / "table3.json").read_text()) == json.loads((only / "table3.json").read_text())
    assert not (both / "table1_2a.md").exists()
    assert ev.main(["--runs", str(tmp_path / "none"), "--data", slp_root, "--out", str(out)]) == 2


def test_bundle_of_smoke_runs_predict_and_the_cli(keypoint_runs, fusion_run, regressor_run, slp_root, tmp_path):
    """`patient-jax bundle` of the smoke runs (and a smoke regressor on a small body), read by
    `load_pretrained(path)`, predicting a rendered frame; `patient-jax predict` writes its files."""
    import cv2

    from patient_jax import load_pretrained, predict
    from patient_jax.app import cli
    from data_synth.slp_layout import DEPTH_K as SLP_DEPTH_K

    kp = keypoint_runs[0]
    reg, _, body, _ = regressor_run
    out = tmp_path / "b.npz"
    assert cli.main(["bundle", "--rgb", str(kp["rgb"]), "--depth", str(kp["depth"]), "--fusion", str(fusion_run),
                     "--regressor", str(reg), "--out", str(out), "--passes", "1"]) == 0
    params = load_pretrained(out)
    assert params.config.input_size == 32 and params.config.rgb_arch == "micro"
    assert params.config.regressor_arch == "tiny" and params.body.num_vertices == 400
    # the bundle holds the runs' last checkpoints (float16)
    from patient_jax.training import load_checkpoint

    v, _ = load_checkpoint(kp["depth"], "last")
    np.testing.assert_allclose(np.asarray(params.depth["params"]["head"]["kernel"]),
                               np.asarray(v["params"]["head"]["kernel"]), rtol=2e-3, atol=1e-4)
    # a wrong run for a branch: a clear error, exit 2
    assert cli.main(["bundle", "--rgb", str(kp["depth"]), "--depth", str(kp["depth"]), "--fusion", str(fusion_run),
                     "--regressor", str(reg), "--out", str(tmp_path / "bad.npz")]) == 2
    assert cli.main(["bundle", "--runs", str(tmp_path / "none"), "--out", str(tmp_path / "bad.npz")]) == 2

    # --from: another bundle's detectors and fusion (here v1's shipped ones) beside this regressor run
    from patient_jax.infer.bundles import bundle_meta

    mixed = tmp_path / "mixed.npz"
    assert cli.main(["bundle", "--from", "synthetic-small-v1", "--regressor", str(reg), "--out", str(mixed)]) == 0
    v1, m = load_pretrained("synthetic-small-v1"), load_pretrained(mixed)
    leaves = lambda t: jax.tree_util.tree_leaves(t)  # noqa: E731
    for part in ("rgb", "depth", "fusion"):  # float16 -> float16: exact
        for a, b in zip(leaves(getattr(v1, part)), leaves(getattr(m, part)), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(leaves(params.regressor), leaves(m.regressor), strict=True):  # the same run as `out`'s
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = dataclasses.replace(v1.config, **{f: getattr(params.config, f) for f in (
        "regressor_arch", "regressor_heatmap_size", "regressor_sigma", "regressor_conf_ref", "body_model")})
    assert m.config == want and m.config.passes == v1.config.passes  # passes: the base bundle's unless given
    assert bundle_meta(mixed)["runs"]["regressor"] == str(reg.resolve())
    assert bundle_meta(mixed)["from"] == "synthetic-small-v1"
    # --tuned: a validation sweep's choice into the config, nothing else changed
    def sweep(name, **info):
        (tmp_path / name).write_text(json.dumps({"info": info}))
        return tmp_path / name

    good = sweep("good.json", field="plane_below", chosen=0.45, split="validation (danaLab 81-90)")
    tuned = tmp_path / "tuned.npz"
    assert cli.main(["bundle", "--from", str(out), "--tuned", str(good), "--out", str(tuned)]) == 0
    t = load_pretrained(tuned)
    assert t.config == dataclasses.replace(params.config, plane_below=0.45)
    for a, b in zip(leaves((params.rgb, params.depth, params.fusion, params.regressor)),
                    leaves((t.rgb, t.depth, t.fusion, t.regressor)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert bundle_meta(tuned)["settings"] == {"plane_below": 0.45}
    on_test = sweep("test.json", field="plane_below", chosen=0.45, split="test (danaLab 91-102)")
    shape = sweep("shape.json", field="input_size", chosen=64, split="validation (danaLab 81-90)")
    for bad in (["--from", str(out), "--regressor", str(reg), "--runs", str(tmp_path)],  # runs and --from
                ["--from", str(tmp_path / "body.npz"), "--regressor", str(reg)],  # not a bundle
                ["--from", str(out), "--tuned", str(tmp_path / "none.json")],  # no such sweep
                ["--from", str(out), "--tuned", str(on_test)],  # chosen on the test split
                ["--from", str(out), "--tuned", str(shape)],  # a field that shapes the networks
                ["--runs", str(tmp_path), "--tuned", str(good)]):  # a sweep without the bundle it was made with
        assert cli.main(["bundle", *bad, "--out", str(tmp_path / "bad.npz")]) == 2, bad

    # the CLI on one synthetic SLP frame: its three files
    od = tmp_path / "pred"
    assert cli.main(["predict", "--slp", str(slp_root), "--subject", "91", "--frame", "1", "--cover", "cover1",
                     "--weights", str(out), "--out", str(od)]) == 0
    d = json.loads((od / "prediction.json").read_text())
    assert len(d["keypoints_px"]) == 14 and len(d["pose_axis_angle"]) == 24 and len(d["betas"]) == 10
    assert 0 <= d["score_rgb_more_reliable"] <= 1 and "synthetic data only" in d["note"]
    import trimesh

    mesh = trimesh.load(od / "mesh.ply", process=False)
    assert mesh.vertices.shape == (400, 3)
    # camera coordinates: the mesh lies in front of the camera, about as far as the bed (2 m)
    assert 1.0 < float(np.median(mesh.vertices[:, 2])) < 3.5
    img = cv2.imread(str(od / "overlay.png"))
    assert img is not None and img.shape == (512, 2 * 424, 3) and img.std() > 5
    # the same frame from files: --rgb and --depth (16-bit PNG, mm), --intrinsics as text
    from patient_jax.data.frames import slp_rgbd

    rgbd, K, _ = slp_rgbd(slp_root, 91, 1, "cover1")
    cv2.imwrite(str(tmp_path / "rgb.png"), np.round(rgbd[..., 2::-1] * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(rgbd[..., 3] * 1000).astype(np.uint16))
    np.savetxt(tmp_path / "K.txt", K)
    od2 = tmp_path / "pred2"
    assert cli.main(["predict", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                     "--intrinsics", str(tmp_path / "K.txt"), "--weights", str(out), "--out", str(od2)]) == 0
    d2 = json.loads((od2 / "prediction.json").read_text())
    np.testing.assert_allclose(d2["keypoints_px"], d["keypoints_px"], atol=1.0)
    # bad command lines: exit 2 with a message
    assert cli.main(["predict", "--rgb", str(tmp_path / "rgb.png"), "--weights", str(out), "--out", str(od2)]) == 2
    assert cli.main(["predict", "--slp", str(slp_root), "--subject", "91", "--frame", "9", "--weights", str(out),
                     "--out", str(od2)]) == 2
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    assert cli.main(["predict", "--rgb", str(small), "--depth", str(tmp_path / "depth.png"), "--weights", str(out),
                     "--out", str(od2)]) == 2
    # predict in-process agrees with the CLI's file
    p = predict(params, rgbd, K)
    np.testing.assert_allclose(np.asarray(p.keypoints), d["keypoints_px"], atol=0.02)
    assert SLP_DEPTH_K.shape == (3, 3)

    # patient-jax quickstart at a test size, on this module's frames (--data: no rendering)
    qs = tmp_path / "qs"
    assert cli.main(["quickstart", "--out", str(qs), "--weights", str(out), "--data", str(slp_root), "--subjects",
                     "91-91", "--batch", "1"]) == 0
    text = (qs / "REPORT.md").read_text()
    assert "synthetic" in text.lower() and "not a medical device" in text
    for c in ("all", "uncover", "cover1", "cover2"):
        assert f"| {c} |" in text
    m = json.loads((qs / "metrics.json").read_text())
    assert m["info"]["n"] == 2 * 3 and m["results"]["uncover"]["frames"] == 2
    for c in m["results"].values():
        assert all(np.isfinite(v) for v in c.values()) and 0 <= c["RGBD pck03_%"] <= 100
    # its numbers are the frames' own: the fused 2D error recomputed here from predictions.csv
    rows = (qs / "predictions.csv").read_text().splitlines()
    assert len(rows) == 1 + 6 and rows[0].startswith("subject,frame,cover,score")
    err = np.mean([float(r.split(",")[5]) for r in rows[1:]])
    assert abs(err - m["results"]["all"]["RGBD mpjpe_px"]) < 0.01
    for c in ("uncover", "cover1", "cover2"):
        img = cv2.imread(str(qs / f"sheet_{c}.png"))
        assert img is not None and img.std() > 5
    assert len(list((qs / "meshes").glob("*.ply"))) == 3
    # refine and the isocentering in the quickstart's report (the frames have empty-table frames)
    assert "## Depth refinement" in text and "## CT isocentering" in text
    clin = m["clinical"]
    assert set(clin["isocenter_mm"]["refine"]) == {"abdomen", "thorax", "head"}
    assert all(np.isfinite(v) and v >= 0 for r in clin["isocenter_mm"].values() for v in r.values())
    assert clin["mesh"]["refine"]["all"]["frames"] == 6

    # patient-jax isocenter: calibrate on the rig's empty-table frame, save it, reuse it
    empty = slp_root / "danaLab" / "00091" / "depthRaw" / "empty" / "000001.npy"
    io_ = tmp_path / "iso"
    base = ["isocenter", "--slp", str(slp_root), "--subject", "91", "--frame", "1", "--weights", str(out)]
    assert cli.main([*base, "--protocol", "abdomen", "--empty-depth", str(empty), "--save-calibration",
                     str(tmp_path / "cal.json"), "--out", str(io_)]) == 0
    r = json.loads((io_ / "isocenter.json").read_text())
    # (the smoke networks' mesh is far from a body: its abdomen may hold no vertex, which gives 0, not a crash)
    assert r["refined"] and r["part"] == "abdomen" and r["part_vertices"] >= 0
    assert 0 <= r["thickness_m"] < 1.0 and r["centre_height_m"] == pytest.approx(r["thickness_m"] / 2)
    assert r["table_move_m"] == pytest.approx(0.15 - r["centre_height_m"])
    assert r["refine_loss"]["after"]["total"] <= r["refine_loss"]["before"]["total"]
    assert cv2.imread(str(io_ / "side_view.png")) is not None and (io_ / "mesh.ply").is_file()
    assert cli.main([*base, "--protocol", "head", "--calibration", str(tmp_path / "cal.json"), "--no-refine",
                     "--out", str(io_ / "head")]) == 0
    assert not json.loads((io_ / "head" / "isocenter.json").read_text())["refined"]
    # no calibration, or two: exit 2; a missing calibration file: exit 2
    assert cli.main([*base, "--protocol", "head", "--out", str(io_)]) == 2
    assert cli.main([*base, "--protocol", "head", "--empty-depth", str(empty), "--calibration",
                     str(tmp_path / "cal.json"), "--out", str(io_)]) == 2
    assert cli.main([*base, "--protocol", "head", "--calibration", str(tmp_path / "none.json"), "--out",
                     str(io_)]) == 2

    # patient-jax predict-all --refine on two frames, one at a time with the rig's calibration: the
    # quickstart's refine (the same shapes and config), the refined fit beside predict's fields, which
    # equal a run without --refine
    from patient_jax.infer import fitting

    sel = ["predict-all", "--slp", str(slp_root), "--subjects", "91-91", "--covers", "cover1", "--weights", str(out),
           "--batch", "1", "--no-progress"]
    n0 = fitting.TRACES["refine"]
    assert cli.main([*sel, "--out", str(tmp_path / "pa_r"), "--refine", "--calibration",
                     str(tmp_path / "cal.json")]) == 0
    assert fitting.TRACES["refine"] == n0  # no new trace: the quickstart's compile
    assert cli.main([*sel, "--out", str(tmp_path / "pa")]) == 0
    recs = {k: [json.loads(x) for x in (tmp_path / k / "predictions.jsonl").read_text().splitlines()]
            for k in ("pa", "pa_r")}
    assert len(recs["pa"]) == 2 and [r["frame"] for r in recs["pa"]] == [r["frame"] for r in recs["pa_r"]]
    for a, b in zip(recs["pa"], recs["pa_r"]):
        fit = b.pop("refined")
        assert 0.0 <= fit["fit_quality"] <= 1.0 and np.shape(fit["pose_axis_angle"]) == (24, 3)
        assert np.shape(fit["keypoints3d_m"]) == (14, 3) and fit["hypothesis"] >= 0
        a.pop("timing_s"), b.pop("timing_s")
        assert a == b


def test_measured_finder_and_detector_errors_feed_the_crop_jitter_and_the_regressor_noise(
        keypoint_runs, fusion_run, regressor_run, slp_root, tmp_path):
    """The finder's box errors and the detectors' fused errors, measured on validation subjects
    only, become a keypoint run's crop jitter and a regressor run's input noise and confidence scale."""
    import csv

    from patient_jax.data.pipeline import read_jitter, read_residuals
    from patient_jax.evaluate.finder import measure_finder
    from patient_jax.infer.runs import bundle_runs
    from patient_jax.infer.bundles import load_bundle

    with pytest.raises(ValueError, match="validation subjects"):
        measure_finder(slp_root, tmp_path / "f", subjects=[91])
    path = measure_finder(slp_root, tmp_path / "finder", subjects=[81, 82], progress=False)
    with open(path.parent / "finder_errors.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 3 and {int(r["subject"]) for r in rows} == {81, 82}
    sx = np.array([float(r["shift_x"]) for r in rows])
    ls = np.array([float(r["log_scale"]) for r in rows])
    j = read_jitter(path)
    np.testing.assert_allclose(j["shift_mean"][0], np.mean(sx), atol=1e-6)
    np.testing.assert_allclose(j["log_scale_std"], np.std(ls), atol=1e-6)
    # a depth detector trained on crops jittered by them (cached with context around the nominal crop)
    wd = tmp_path / "kp_jitter"
    mod = script("train_keypoints")
    assert mod.main(["--config", "smoke", "--workdir", str(wd), "--set", f"data_root={slp_root}", "--set",
                     "modality=depth", "--set", f"crop_jitter={path}", "--set", "augment=true", "--set", "steps=4",
                     "--set", "checkpoint_every=4", "--set", "eval_every=4", "--set", "depth_noise=0.01",
                     "--set", "patch_prob=0.5"]) == 0
    caches = sorted((wd / "data_cache").glob("crops_*.npz"))
    sizes = sorted(int(np.load(c)["rgb"].shape[1]) for c in caches)
    assert sizes == [32, 48]  # the validation crops (32) and the training crops with context 1.5 (48)
    bad = tmp_path / "bad.json"
    bad.write_text('{"jitter": {"shift_mean": [0]}}')
    with pytest.raises(ValueError, match="finder_errors.json"):
        read_jitter(bad)
    with pytest.raises(FileNotFoundError, match="measure_finder"):
        read_jitter(tmp_path / "none.json")

    # the detectors' fused errors on the validation frames (the regressor_run fixture measured
    # them on subjects 81 and 82), normalised by each frame's crop side
    reg, npz, body, runs = regressor_run
    z = np.load(npz)
    side = np.maximum(1.2 * (z["joints"].max(1) - z["joints"].min(1)).max(-1), 16.0)
    np.testing.assert_allclose(z["error"], (z["keypoints"] - z["joints"]) / side[:, None, None], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(z["conf_ref"]), np.percentile(z["confidence"], 90), rtol=1e-6)
    res = read_residuals(npz)
    assert res["error"].shape == (12, 14, 2)
    # the regressor trained on them: its bundle draws predict's heatmaps with the same confidence scale
    out = bundle_runs(runs / "rgb", runs / "depth", runs / "fusion", reg, tmp_path / "b.npz")
    cfg = load_bundle(out, smpl.load(body)).config
    assert cfg.regressor_conf_ref == pytest.approx(float(z["conf_ref"]), rel=1e-6)
    assert cfg.depth_input == "table"
    broken = tmp_path / "broken.npz"
    np.savez(broken, error=np.zeros((3, 14, 2)))
    with pytest.raises(ValueError, match="detector_errors.npz"):
        read_residuals(broken)
