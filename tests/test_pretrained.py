"""The shipped weights (`load_pretrained()`) through `predict` on freshly rendered held-out
frames, and `patient-jax quickstart` at a test size.

The frames: danaLab test-split subjects (the weights saw subjects 1-30 only) with a scene
seed the training data never used; the metrics here are numpy, written out below, not
`patient_jax.metrics`. CI never trains these weights: they ship in the package."""

import json

import cv2
import numpy as np
import pytest

from patient_jax import inference as I

SUBJECTS = [95, 96, 97, 98]
BATCH = 4  # the quickstart's and the tests' predict batch: one compile for the module
# PCK@0.3 on these 4 uncovered frames: the shipped weights score 0.875 (one frame of the four at 0.5);
# on the 72 uncovered frames of the danaLab test split, 0.902 (MODEL_CARD.md)
PCK_FLOOR = 0.80


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    from patient_jax.quickstart import run_quickstart

    out = tmp_path_factory.mktemp("quickstart")
    report = run_quickstart(out, subjects=SUBJECTS, frames=1, seed=7, batch=BATCH, meshes=2, progress=False)
    return out, report


@pytest.fixture(scope="module")
def shipped():
    return I.load_pretrained()


def test_the_shipped_file_is_small_and_complete(shipped):
    path = I.PRETRAINED["synthetic-small"]
    assert path.stat().st_size <= 25e6
    assert (path.parent / "MODEL_CARD.md").is_file()
    assert shipped.config.passes == 2 and shipped.config.head == "softmax"


def test_quickstart_writes_its_report(quick):
    out, report = quick
    text = report.read_text()
    assert "synthetic" in text.lower() and "not a medical device" in text
    for c in ("all", "uncover", "cover1", "cover2"):
        assert f"| {c} |" in text
    m = json.loads((out / "metrics.json").read_text())
    assert m["info"]["n"] == len(SUBJECTS) * 3
    r = m["results"]
    assert r["all"]["frames"] == 12 and r["uncover"]["frames"] == 4
    for c in r.values():
        assert all(np.isfinite(v) for v in c.values())
        assert 0 <= c["RGBD pck03_%"] <= 100 and 0 <= c["score"] <= 1
    for c in ("uncover", "cover1", "cover2"):
        img = cv2.imread(str(out / f"sheet_{c}.png"))
        assert img is not None and img.std() > 5
    assert len(list((out / "meshes").glob("*.ply"))) == 2
    rows = (out / "predictions.csv").read_text().splitlines()
    assert len(rows) == 1 + 12 and rows[0].startswith("subject,frame,cover,score")


def _uncovered(out):
    from patient_jax.datasets import SLPDataset

    ds = SLPDataset(out / "slp", split="all", covers=("uncover",), subjects=SUBJECTS)
    exs = [ds[i] for i in range(len(ds))]
    x = np.stack([np.concatenate([e["rgb"] / 255.0, e["depth"][..., None]], -1).astype(np.float32) for e in exs])
    K = np.stack([e["extras"]["depth_K"] for e in exs]).astype(np.float32)
    return exs, x, K


def test_shipped_weights_find_and_pose_uncovered_patients(quick, shipped):
    out, _ = quick
    exs, x, K = _uncovered(out)
    assert len(exs) == BATCH
    n0 = I.TRACES["predict"]
    p = I.predict(shipped, x, K)
    assert I.TRACES["predict"] == n0  # the quickstart compiled this shape already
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
