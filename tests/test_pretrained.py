"""The shipped weights (`load_pretrained()`) through `predict` on freshly rendered held-out
frames (the quickstart is tested with a smoke bundle in test_experiments_keypoints.py).

The frames: danaLab test-split subjects (the weights saw subjects 1-30 only) with a scene
seed the training data never used; the metrics here are numpy, written out below, not
`patient_jax.metrics`. CI never trains these weights: they ship in the package."""

import json

import cv2
import numpy as np
import pytest

from patient_jax import infer as I
from patient_jax.infer import pipeline

SUBJECTS = [95, 96, 97, 98]
BATCH = 4  # the uncovered frames: one predict call
# PCK@0.3 on these 4 uncovered frames: the shipped weights score 0.875 (one frame of the four at 0.5);
# on the 72 uncovered frames of the danaLab test split, 0.902 (MODEL_CARD.md)
PCK_FLOOR = 0.80


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    import smpl
    from data_synth.slp import write_slp

    out = tmp_path_factory.mktemp("held_out")
    write_slp(out / "slp", smpl.load("open"), SUBJECTS, 1, seed=7, progress=False)
    return out, None


@pytest.fixture(scope="module")
def shipped():
    return I.load_pretrained()


def test_the_shipped_file_is_small_and_complete(shipped):
    path = I.PRETRAINED["synthetic-small"]
    assert path.stat().st_size <= 25e6
    assert (path.parent / "MODEL_CARD.md").is_file()
    assert shipped.config.passes == 2 and shipped.config.head == "softmax"


def _uncovered(out):
    from patient_jax.datasets import SLPDataset

    ds = SLPDataset(out / "slp", split="all", covers=("uncover",), subjects=SUBJECTS)
    exs = [ds[i] for i in range(len(ds))]
    x = np.stack([np.concatenate([e["rgb"] / 255.0, e["depth"][..., None]], -1).astype(np.float32) for e in exs])
    K = np.stack([e["extras"]["depth_K"] for e in exs]).astype(np.float32)
    return exs, x, K


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_shipped_weights_find_and_pose_uncovered_patients(quick, shipped):
    out, _ = quick
    exs, x, K = _uncovered(out)
    assert len(exs) == BATCH
    n0 = pipeline.TRACES["predict"]
    p = I.predict(shipped, x, K)
    I.predict(shipped, x, K)
    assert pipeline.TRACES["predict"] == n0 + 1  # one compile for the shape
    gt = np.stack([e["joints"] for e in exs])
    err = np.linalg.norm(np.asarray(p.keypoints) - gt, axis=-1)  # [B, 14] px
    torso = np.linalg.norm(gt[:, 8] - gt[:, 3], axis=-1)  # R_Shoulder - L_Hip
    pck = float(np.mean(err < 0.3 * torso[:, None]))
    assert pck >= PCK_FLOOR, (pck, err.mean(1))
    assert np.all((np.asarray(p.score) > 0) & (np.asarray(p.score) < 1))
    assert np.all(np.asarray(p.presence) == 1.0)
    # the mesh sits where the patient is: the hips' midpoint within 12 cm of the truth, in the camera frame
    kp3 = np.stack([e["extras"]["keypoints3d"] @ e["extras"]["depth_R"].T + e["extras"]["depth_t"] for e in exs])
    hips = lambda a: (a[:, 2] + a[:, 3]) / 2  # noqa: E731
    d = np.linalg.norm(hips(np.asarray(p.keypoints3d)) - hips(kp3), axis=-1)
    assert np.all(d < 0.12), d
    # and its projection lands on the fused keypoints
    proj = np.einsum("bij,bkj->bki", K, np.asarray(p.keypoints3d))
    proj = proj[..., :2] / proj[..., 2:]
    assert float(np.median(np.linalg.norm(proj - np.asarray(p.keypoints), axis=-1))) < 25
