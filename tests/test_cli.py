"""The patient-jax command line."""

import json

import numpy as np
import pytest

from patient_jax.app.cli import main


def test_demo_writes_meshes_and_summary(tmp_path, small_model):
    import smpl

    model_path = smpl.save_npz(small_model, tmp_path / "m.npz")
    out = tmp_path / "demo"
    assert main(["demo", "--model", str(model_path), "--out", str(out), "--n", "3", "--meshes", "2",
                 "--pairs", "0", "--scenes", "0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_bodies"] == 3 and len(summary["meshes"]) == 2
    assert (out / "body_001.ply").is_file()
    assert set(summary["joints"]) == set(smpl.SMPL_JOINT_NAMES)
    assert np.all(np.isfinite([v for xyz in summary["joints"].values() for v in xyz]))


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["info", "--model", str(tmp_path / "missing.pkl")]) == 2
    assert "missing.pkl" in capsys.readouterr().err


def test_synth_slp_argument_errors(tmp_path, capsys):
    assert main(["synth-slp", "--subjects", "0", "--out", str(tmp_path)]) == 2
    assert "--subjects" in capsys.readouterr().err


def test_synth_slp_subject_ranges():
    from data_synth.slp_layout import parse_subjects

    assert parse_subjects("3") == [1, 2, 3]
    assert parse_subjects("91-102") == list(range(91, 103))
    assert parse_subjects("1-2, 91-92,7") == [1, 2, 91, 92, 7]
    for bad in ("0", "5-3", "a-b", "1-3,2", ""):
        with pytest.raises(ValueError, match="--subjects"):
            parse_subjects(bad)


def _one_line_error(capsys, cmd: str, *fragments: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"patient-jax {cmd}: error: ") and "\n" not in err, err
    for f in fragments:
        assert f in err, (f, err)
    return err


def test_every_command_exits_2_with_one_line_for_an_output_it_cannot_write(tmp_path, capsys):
    bad = "/dev/null/x"  # under a file: no folder can be made there
    frame = ["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "d.npy")]
    for cmd, argv in {"body": ["--out", bad], "synth-pairs": ["--out", bad], "synth-slp": ["--out", bad],
                      "demo": ["--out", bad], "predict": [*frame, "--out", bad],
                      "isocenter": [*frame, "--protocol", "head", "--calibration", "c.json", "--out", bad],
                      "bundle": ["--runs", str(tmp_path), "--out", bad + "/b.npz"],
                      "quickstart": ["--out", bad], "predict-all": ["--folder", str(tmp_path), "--out", bad],
                      "export": ["--out", bad + "/p.jaxexport"]}.items():
        assert main([cmd, *argv]) == 2, cmd
        _one_line_error(capsys, cmd, "/dev/null/x")
    # a folder where a file is to be written
    assert main(["bundle", "--runs", str(tmp_path), "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "bundle", str(tmp_path))


def test_every_command_exits_2_with_one_line_for_missing_or_corrupt_inputs(tmp_path, capsys):
    import cv2

    out = ["--out", str(tmp_path / "o")]
    rgb, depth = tmp_path / "rgb.png", tmp_path / "d.npy"
    cv2.imwrite(str(rgb), np.full((64, 64, 3), 128, np.uint8))
    np.save(depth, np.full((64, 64), 1.5, np.float32))
    frame = ["--rgb", str(rgb), "--depth", str(depth)]
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    (tmp_path / "junk.npz").write_bytes(b"not a bundle")
    (tmp_path / "junk.json").write_text("{not json")
    cases = [
        ("info", ["--model", str(tmp_path / "none.pkl")], "none.pkl"),
        ("info", ["--model", str(tmp_path / "junk.pkl")], "junk.pkl"),
        ("body", ["--model", str(tmp_path / "junk.pkl"), *out], "junk.pkl"),
        ("synth-pairs", ["--model", str(tmp_path / "none.npz"), *out], "none.npz"),
        ("predict", ["--rgb", str(tmp_path / "none.png"), "--depth", str(depth), *out], "none.png"),
        ("predict", ["--rgb", str(rgb), "--depth", str(tmp_path / "junk.npy"), *out], "junk.npy"),
        ("predict", ["--rgb", str(tmp_path / "junk.png"), "--depth", str(depth), *out], "junk.png"),
        ("predict", [*frame, "--weights", str(tmp_path / "junk.npz"), *out], "junk.npz"),
        ("predict", [*frame, "--weights", str(tmp_path / "none.npz"), *out], "none.npz"),
        ("predict", ["--slp", str(tmp_path / "none"), "--subject", "1", "--frame", "1", *out], "none"),
        ("isocenter", [*frame, "--protocol", "head", "--calibration", str(tmp_path / "junk.json"), *out],
         "junk.json"),
        ("isocenter", [*frame, "--protocol", "head", "--empty-depth", str(tmp_path / "none.npy"), *out], "none.npy"),
        ("bundle", ["--runs", str(tmp_path / "none"), "--out", str(tmp_path / "b.npz")], "none"),
        ("quickstart", ["--data", str(tmp_path / "none"), "--subjects", "91", *out], "none"),
        ("predict-all", ["--folder", str(tmp_path / "none"), *out], "none"),
        ("predict-all", ["--slp", str(tmp_path / "none"), *out], "none"),
        ("export", ["--weights", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "p.jaxexport")], "junk.npz"),
    ]
    for cmd, argv, name in cases:
        assert main([cmd, *argv]) == 2, (cmd, argv)
        _one_line_error(capsys, cmd, name)
