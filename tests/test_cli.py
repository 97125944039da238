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
