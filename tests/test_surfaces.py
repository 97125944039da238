"""`infer.surfaces`: the sample grid, the inputs, and the shipped surface head on a hand-made
frame (a box "cover" over part of a cylinder "body" on a flat mattress, seen from above), with
the regions' true classes known by construction; the file format's error paths. (The head on
rendered frames against their labels: test_pretrained.py.)"""

import numpy as np
import pytest

from patient_jax.infer import surfaces as S

H, W = 512, 424
K = np.array([[367.8, 0, 208.1], [0, 367.8, 259.7], [0, 0, 1]], np.float32)
CAM = 2.0  # the mattress, metres below the camera looking straight down
R_CYL, AXIS_H = 0.12, 0.12  # the cylinder's radius and its axis' height above the mattress
COVER_TOP, COVER_HALF = 0.29, 0.27  # the box: its top's height, its half width (x); over y >= 0


def _frame():
    """`rgbd [H, W, 4]`, the cylinder's surface points (its "mesh"), and per pixel the truth."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    z = np.full((H, W), CAM, np.float32)
    truth = np.zeros((H, W), np.uint8)
    # the cylinder along y (|y| < 0.75 m): its top height at x, found along each ray (two fixed-point steps)
    for _ in range(3):
        x, y = rx * z, ry * z
        h = np.where((np.abs(x) < R_CYL) & (np.abs(y) < 0.75), AXIS_H + np.sqrt(np.maximum(R_CYL**2 - x**2, 0)), 0)
        z = CAM - h
    truth[h > 0] = 1
    zb = CAM - COVER_TOP
    xb, yb = rx * zb, ry * zb
    box = (np.abs(xb) < COVER_HALF) & (yb >= 0) & (yb < 0.8)
    z = np.where(box, zb, z)
    truth[box] = 2
    rgb = np.empty((H, W, 3), np.float32)
    rgb[:] = (0.82, 0.82, 0.80)  # the mattress
    rgb[truth == 1] = (0.80, 0.60, 0.50)  # skin
    rgb[truth == 2] = (0.30, 0.42, 0.65)  # a blue blanket
    a = np.linspace(0, 2 * np.pi, 48)
    ys = np.linspace(-0.75, 0.75, 120)
    ring = np.stack([R_CYL * np.cos(a), np.zeros_like(a), AXIS_H + R_CYL * np.sin(a)], -1)
    mesh = np.concatenate([ring + [0, y, 0] for y in ys])  # (x, y, height)
    verts = np.stack([mesh[:, 0], mesh[:, 1], CAM - mesh[:, 2]], -1).astype(np.float32)
    return np.concatenate([rgb, z[..., None]], -1), verts, truth


def test_box_grid_and_labels_sample_the_same_pixels():
    box = np.array([100.3, 50.8, 200.0], np.float32)
    ix, iy, inside = (np.asarray(a) for a in S.box_grid(box, 8, (H, W)))
    g = (np.arange(8) + 0.5) / 8
    np.testing.assert_array_equal(ix.reshape(8, 8)[0], np.round(box[0] - 0.5 + g * box[2]).astype(int))
    np.testing.assert_array_equal(iy.reshape(8, 8)[:, 0], np.round(box[1] - 0.5 + g * box[2]).astype(int))
    assert inside.all()
    lab = np.arange(H * W, dtype=np.int64).reshape(H, W) % 3
    np.testing.assert_array_equal(np.asarray(S.grid_labels(lab, box, 8)).reshape(-1), lab[iy, ix])


def test_inputs_hold_rgb_height_validity_and_the_silhouette():
    rgbd, verts, truth = _frame()
    box = np.array([K[0, 2] - 180, K[1, 2] - 180, 360], np.float32)
    x, smp = S.surface_inputs(rgbd, K, box, np.array([0, 0, -1.0], np.float32), CAM, verts, 64)
    x = np.asarray(x).reshape(-1, S.NUM_CHANNELS)
    ix, iy, _ = (np.asarray(a) for a in S.box_grid(box, 64, (H, W)))
    np.testing.assert_allclose(x[:, :3], rgbd[iy, ix, :3] - 0.5, atol=1e-6)
    np.testing.assert_allclose(x[:, 3], S.HEIGHT_SCALE * (CAM - rgbd[iy, ix, 3]), atol=2e-5)
    assert np.all(x[:, 4] == 1)
    sil = x[:, 5] > 0
    assert sil[truth[iy, ix] == 1].mean() > 0.95 and sil[(truth[iy, ix] == 0)].mean() < 0.3


def test_the_shipped_head_on_a_box_cover_over_a_cylinder():
    rgbd, verts, truth = _frame()
    head = S.load_surface_head()
    box = np.array([K[0, 2] - 180, K[1, 2] - 180, 360], np.float32)
    x, _ = S.surface_inputs(rgbd, K, box, np.array([0, 0, -1.0], np.float32), CAM, verts, head.grid)
    cls = np.asarray(S.surface_probs(head, x)).reshape(-1, 3).argmax(-1)
    ix, iy, _ = (np.asarray(a) for a in S.box_grid(box, head.grid, (H, W)))
    t = truth[iy, ix]
    # away from the regions' edges (2 cells): edges are ambiguous at the grid's resolution
    from scipy.ndimage import binary_erosion

    for c in range(3):
        core = binary_erosion((t == c).reshape(head.grid, head.grid), iterations=2).reshape(-1)
        assert core.sum() > 20
        acc = float(np.mean(cls[core] == c))
        assert acc > 0.8, (S.SURFACES[c], acc, np.bincount(cls[core], minlength=3))


def test_surface_head_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="surface head not found"):
        S.load_surface_head("surface-nonexistent")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read the surface head"):
        S.load_surface_head(bad)
    head = S.load_surface_head()
    ok = S.save_surface_head(tmp_path / "h.npz", head)
    assert S.load_surface_head(ok).width == head.width
    z = dict(np.load(ok, allow_pickle=False))
    z["params/classifier/kernel"] = z["params/classifier/kernel"][..., :2]
    np.savez(tmp_path / "shape.npz", **z)
    with pytest.raises(ValueError, match="classifier/kernel has shape"):
        S.load_surface_head(tmp_path / "shape.npz")


def test_surface_scores_by_hand_and_the_configs_checks():
    from patient_jax.train.tasks.surface import SurfaceConfig, get_config, surface_scores

    labels = np.array([[[0, 1], [2, 2]], [[0, 0], [1, 2]]])  # 2 frames of 2 x 2 samples
    pred = np.array([[[0, 1], [2, 0]], [[0, 1], [1, 2]]])
    probs = np.eye(3)[pred]
    s = surface_scores(probs, labels, np.array([0, 2]))
    assert s["accuracy"] == pytest.approx(6 / 8)
    assert s["recall_other"] == pytest.approx(2 / 3) and s["recall_body"] == 1.0 and s["recall_cover"] == pytest.approx(2 / 3)
    assert s["precision_body"] == pytest.approx(2 / 3)  # 3 predicted body, 2 right
    assert s["accuracy_uncover"] == pytest.approx(3 / 4) and s["accuracy_cover2"] == pytest.approx(3 / 4)
    assert "accuracy_cover1" not in s
    assert get_config("smoke").grid % 4 == 0
    with pytest.raises(ValueError, match="multiple of 4"):
        SurfaceConfig(grid=30)
    with pytest.raises(ValueError, match="class_weights"):
        SurfaceConfig(class_weights=(1.0, 2.0))
