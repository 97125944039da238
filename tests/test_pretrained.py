"""The shipped weights (`load_pretrained()`) through `predict` on freshly rendered frames
(the quickstart is tested with a smoke bundle in test_experiments_keypoints.py).

The frames: one pose of four danaLab test-split subjects (the weights saw the randomised
training subjects 1-80 only) and of four held-out-domain subjects (heldoutLab: outside every
training range), each under the three covers, with a scene seed (7) that neither the training
data nor the model card's figures used. The metrics here are numpy, written out below, not
`patient_jax.metrics`. CI never trains these weights: they ship in the package."""

import numpy as np
import pytest

from patient_jax import infer as I
from patient_jax.infer import pipeline

SUBJECTS = {"danaLab": [95, 96, 97, 98], "heldoutLab": [1, 2, 3, 4]}
SEED = 7
BATCH = 12  # a lab's 4 subjects x 3 covers: one predict call, one compile for both labs
# Floors from the v2 weights (one detector pass, the full-epoch regressor) on these 12 + 12
# frames, with a margin for so few frames: measured danaLab PCK@0.3 (14 joints) 0.899, 2D MPJPE
# 12.0 px, PA-MPJPE 56.3 mm; heldoutLab 0.988, 8.4 px, 42.8 mm (on the full test sets,
# MODEL_CARD.md: 96.2% / 10.6 px / 57.5 mm and 92.2% / 12.7 px / 60.5 mm)
FLOORS = {"danaLab": {"pck": 0.85, "mpjpe_px": 16.0, "pa_mm": 70.0},
          "heldoutLab": {"pck": 0.90, "mpjpe_px": 12.0, "pa_mm": 60.0}}


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    import smpl
    from data_synth.slp import write_slp
    from patient_jax.datasets import SLPDataset

    out = tmp_path_factory.mktemp("fresh") / "slp"
    body = smpl.load("open")
    by_lab = {}
    for lab, ids in SUBJECTS.items():
        # batch=1: one frame a subject and cover, so no padded frames are rendered (the default
        # batch of 3 would render three for each)
        write_slp(out, body, ids, 1, seed=SEED, lab=lab, batch=1, progress=False)
        ds = SLPDataset(out, split="all", lab=lab, subjects=ids)
        exs = [ds[i] for i in range(len(ds))]
        x = np.stack([np.concatenate([e["rgb"] / 255.0, e["depth"][..., None]], -1).astype(np.float32) for e in exs])
        K = np.stack([e["extras"]["depth_K"] for e in exs]).astype(np.float32)
        by_lab[lab] = (exs, x, K)
    by_lab["root"] = out
    return by_lab


@pytest.fixture(scope="module")
def shipped():
    return I.load_pretrained()


def test_the_shipped_file_is_small_and_complete(shipped):
    path = I.PRETRAINED["synthetic-small"]
    assert path.stat().st_size <= 25e6
    assert (path.parent / "MODEL_CARD.md").is_file()
    assert shipped.config.head == "softmax"
    # v2: the depth branch reads the height above the fitted table, the regressor the fused confidences
    assert shipped.config.depth_input == "table"
    assert shipped.config.regressor_conf_ref > 0
    assert shipped.config.passes == 1  # chosen on the validation split (MODEL_CARD.md)


def _procrustes_mpjpe(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """[B, K, 3] x 2 -> [B]: the mean joint error after the best similarity transform
    (Umeyama: rotation from the SVD of the centred cross-covariance, then scale, then shift)."""
    out = []
    for p, g in zip(pred.astype(np.float64), gt.astype(np.float64)):
        pc, gc = p - p.mean(0), g - g.mean(0)
        u, s, vt = np.linalg.svd(pc.T @ gc)
        d = np.sign(np.linalg.det(u @ vt))
        D = np.diag([1.0, 1.0, d])
        R = u @ D @ vt  # pc @ R ~ gc
        scale = np.trace(np.diag(s) @ D) / np.sum(pc ** 2)
        out.append(np.linalg.norm(scale * pc @ R - gc, axis=-1).mean())
    return np.array(out)


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
@pytest.mark.parametrize("lab", list(SUBJECTS))
def test_shipped_weights_on_fresh_frames(frames, shipped, lab):
    exs, x, K = frames[lab]
    assert len(exs) == BATCH
    n0 = pipeline.TRACES["predict"]
    p = I.predict(shipped, x, K)
    assert pipeline.TRACES["predict"] <= n0 + 1  # at most one compile for this shape (the other lab shares it)
    gt = np.stack([e["joints"] for e in exs])
    err = np.linalg.norm(np.asarray(p.keypoints) - gt, axis=-1)  # [B, 14] px
    torso = np.linalg.norm(gt[:, 8] - gt[:, 3], axis=-1)  # R_Shoulder - L_Hip
    pck = float(np.mean(err < 0.3 * torso[:, None]))
    floor = FLOORS[lab]
    assert pck >= floor["pck"], (lab, pck, err.mean(1))
    assert float(err.mean()) <= floor["mpjpe_px"], (lab, err.mean(1))
    assert np.all((np.asarray(p.score) > 0) & (np.asarray(p.score) < 1))
    assert np.all(np.asarray(p.presence) == 1.0)
    # the mesh: its pose (Procrustes-aligned joints) and where it sits, in the depth camera's frame
    kp3 = np.stack([e["extras"]["keypoints3d"] @ e["extras"]["depth_R"].T + e["extras"]["depth_t"] for e in exs])
    pa = _procrustes_mpjpe(np.asarray(p.keypoints3d), kp3) * 1000
    assert float(pa.mean()) <= floor["pa_mm"], (lab, pa)
    hips = lambda a: (a[:, 2] + a[:, 3]) / 2  # noqa: E731
    d = np.linalg.norm(hips(np.asarray(p.keypoints3d)) - hips(kp3), axis=-1)
    assert np.all(d < 0.25), (lab, d)  # measured: at most 0.16 m on danaLab's 12 frames, 0.09 m on heldoutLab's
    # and its projection lands on the fused keypoints
    proj = np.einsum("bij,bkj->bki", K, np.asarray(p.keypoints3d))
    proj = proj[..., :2] / proj[..., 2:]
    assert float(np.median(np.linalg.norm(proj - np.asarray(p.keypoints), axis=-1))) < 25


def test_procrustes_reference_is_invariant_to_a_similarity():
    """The numpy reference above: a rotated, scaled, shifted copy scores 0; a bent one does not."""
    rng = np.random.default_rng(0)
    g = rng.normal(size=(1, 14, 3))
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    p = 1.3 * g @ R.T + np.array([0.2, -0.1, 2.0])
    assert _procrustes_mpjpe(p, g)[0] < 1e-9
    q = p.copy()
    q[0, 0] += 0.5
    assert _procrustes_mpjpe(q, g)[0] > 1e-3


# refine under covers: the danaLab frames, each with its scene's true table (a calibration)
SURFACE_FLOOR = 0.93  # the head's accuracy on refine's grid; measured 0.986 on the validation split (MODEL_CARD.md)


@pytest.fixture(scope="module")
def refined(frames, shipped):
    import smpl
    from data_synth.slp_layout import surface_path
    from patient_jax.data.frames import read_surface
    from patient_jax.geometry.table import table_from_extrinsics

    exs, x, K = frames["danaLab"]
    tables = [table_from_extrinsics(e["extras"]["depth_R"], e["extras"]["depth_t"]) for e in exs]
    p = I.predict(shipped, x, K)
    r, aux = I.refine(shipped.body, p, x, K, table=tables)
    surf = [read_surface(surface_path(frames["root"], "danaLab", e["subject"], e["cover"], e["frame"])) for e in exs]
    body = shipped.body
    truth = []
    for e in exs:
        ext = e["extras"]
        o = smpl.forward(body, ext["betas"], ext["pose"], ext["transl"])
        R, t = np.asarray(ext["depth_R"]), np.asarray(ext["depth_t"])
        truth.append((np.asarray(o.vertices) @ R.T + t, np.asarray(o.joints) @ R.T + t))
    return exs, p, r, aux, tables, surf, truth


@pytest.mark.slow
def test_the_surface_head_sees_body_cover_and_bed_on_fresh_frames(refined):
    from patient_jax.infer.surfaces import grid_labels

    exs, p, _, aux, _, surf, _ = refined
    cls = np.asarray(aux["surface"])  # [B, G*G] refine's classes
    lab = np.stack([np.asarray(grid_labels(s, b, 64)).reshape(-1) for s, b in zip(surf, np.asarray(p.box))])
    acc = float(np.mean(cls == lab))
    assert acc >= SURFACE_FLOOR, acc
    covered = np.array([e["cover"] != "uncover" for e in exs])
    # under a cover most samples over the body are the cover's, and refine sees them as such
    assert float(np.mean(cls[covered][lab[covered] == 2] == 2)) > 0.9
    assert float(np.mean(cls[~covered][lab[~covered] == 1] == 1)) > 0.8


@pytest.mark.slow
def test_refine_under_covers_centres_the_abdomen_better_than_predict(refined, shipped):
    from patient_jax.clinical.isocentering import measure

    exs, p, r, aux, tables, _, truth = refined
    body = shipped.body
    err = {"predict": [], "refine": []}
    for i, e in enumerate(exs):
        if e["cover"] == "uncover":
            continue
        true = float(measure(body, truth[i][0], truth[i][1], tables[i], "abdomen").centre_height)
        for m, q in (("predict", p), ("refine", r)):
            err[m].append(abs(float(measure(body, q.vertices[i], q.joints3d[i], tables[i], "abdomen").centre_height)
                              - true))
    assert len(err["refine"]) == 8
    assert np.mean(err["refine"]) < np.mean(err["predict"]), err
    q = np.asarray(aux["quality"])
    assert np.all((q >= 0) & (q <= 1))


@pytest.mark.slow
def test_the_covered_fraction_of_each_part_against_numpy(refined, shipped, frames):
    """`aux["covered"] [B, J]`: of predict's vertices skinned to each joint that project onto a body or
    cover cell of refine's grid over the box, the skinning-weighted share on cover cells."""
    exs, p, r, aux, _, _, _ = refined
    _, _, K = frames["danaLab"]
    w = np.asarray(shipped.body.lbs_weights, np.float64)  # [V, J]
    cls = np.asarray(aux["surface"])
    got = np.asarray(aux["covered"])
    G = 64
    for i in range(len(exs)):
        v = np.asarray(p.vertices[i], np.float64)
        k = np.asarray(K[i], np.float64)
        u = k[0, 0] * v[:, 0] / v[:, 2] + k[0, 2]
        q = k[1, 1] * v[:, 1] / v[:, 2] + k[1, 2]
        x0, y0, side = np.asarray(p.box[i], np.float64)
        cu = np.floor((u - x0 + 0.5) / side * G).astype(int)
        cv = np.floor((q - y0 + 0.5) / side * G).astype(int)
        on = (cu >= 0) & (cu < G) & (cv >= 0) & (cv < G)
        c = np.zeros(len(v), int)
        c[on] = cls[i][cv[on] * G + cu[on]]
        seen = w.T @ (c > 0)
        ref = np.where(seen > 1e-6, (w.T @ (c == 2)) / np.maximum(seen, 1e-6), 0.0)
        np.testing.assert_allclose(got[i], ref, atol=1e-2)  # a few vertices on a cell edge (float32)
        # the body's covered share, and the betas term at the fit: the standard normal prior plus
        # betas_cover x that share x the mean squared distance to predict's betas
        share = np.sum(c == 2) / max(np.sum(c > 0), 1)
        assert float(aux["covered_body"][i]) == pytest.approx(share, abs=1e-2)
        b, b0 = np.asarray(r.betas[i], np.float64), np.asarray(p.betas[i], np.float64)
        cfg = I.RefineConfig()
        want = np.mean(b**2) + cfg.betas_cover * float(aux["covered_body"][i]) * np.mean((b - b0) ** 2)
        assert float(aux["after"]["betas"][i]) == pytest.approx(want, rel=1e-3, abs=1e-6)
    blanket = np.array([e["cover"] == "cover2" for e in exs])
    bare = np.array([e["cover"] == "uncover" for e in exs])
    # under the blanket the pelvis's part is mostly covered; uncovered, hardly anything is
    assert got[blanket][:, 0].mean() > 0.5 and got[bare].mean() < 0.1, (got[blanket][:, 0], got[bare].mean())


# the facing head: sign accuracy where the face is clearly up or down; measured 0.969 and 0.992 on
# validation B and C (180 frames each, RESULTS.md); the floor leaves one miss in these few frames
FACING_FLOOR = 0.85


@pytest.mark.slow
def test_the_facing_head_tells_face_up_from_face_down_on_fresh_frames(refined, shipped, frames):
    """The shipped facing head on the 12 danaLab frames, at predict's keypoints, against the true
    head's forward axis: the rotation chain pelvis -> head composed in numpy (scipy rotations)
    from the scene's pose, dotted with the table's up (the table frame's y)."""
    import jax
    from scipy.spatial.transform import Rotation

    import smpl
    from patient_jax.infer.facing import facing_of, head_crop, load_facing_head

    exs, p, _, _, _, _, _ = refined
    _, x, _ = frames["danaLab"]
    head = load_facing_head()
    est = np.asarray(facing_of(head, jax.vmap(lambda r, k: head_crop(r, k, head.size))(x, p.keypoints)))
    chain = [smpl.SMPL_JOINT_NAMES.index(n) for n in ("Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "Head")]
    truth = []
    for e in exs:
        R = np.eye(3)
        for j in chain:
            R = R @ Rotation.from_rotvec(np.asarray(e["extras"]["pose"][j], np.float64)).as_matrix()
        truth.append(R[1, 2])  # the forward axis (column z) along the table's up (y)
    truth = np.array(truth)
    clear = np.abs(truth) > 0.5
    assert clear.sum() >= 6 and np.all(np.abs(est) < 1)
    acc = float(np.mean(np.sign(est[clear]) == np.sign(truth[clear])))
    assert acc >= FACING_FLOOR, (est, truth)
