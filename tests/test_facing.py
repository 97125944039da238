"""The facing head (`infer.facing`, `models.facing`, `train.tasks.facing`): the crop against numpy,
the facing cosine by hand, the network's and the file's errors, the scores by hand."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from patient_jax import models as M
from patient_jax.infer import facing as FA
from patient_jax.train.tasks import facing as T


def _numpy_crop(rgbd, neck, top, size):
    """The crop, written out: a square of side 2 |top - neck| about their midpoint, its rows from
    the head top to the neck, nearest pixels; the depth about the valid pixels' median."""
    H, W = rgbd.shape[:2]
    up = (top - neck) / np.linalg.norm(top - neck)
    right = np.array([-up[1], up[0]])
    side = 2.0 * np.linalg.norm(top - neck)
    c = (neck + top) / 2
    out = np.zeros((size, size, 5), np.float32)
    vals = []
    for i in range(size):
        for j in range(size):
            g_r, g_c = (i + 0.5) / size - 0.5, (j + 0.5) / size - 0.5
            x, y = c + side * (g_c * right - g_r * up)
            ix, iy = int(np.round(x)), int(np.round(y))
            if 0 <= ix < W and 0 <= iy < H:
                out[i, j, :3] = rgbd[iy, ix, :3] - 0.5
                if rgbd[iy, ix, 3] > 0:
                    out[i, j, 3] = rgbd[iy, ix, 3]
                    out[i, j, 4] = 1.0
                    vals.append(rgbd[iy, ix, 3])
    med = np.median(vals)
    out[..., 3] = np.where(out[..., 4] > 0, 10.0 * (out[..., 3] - med), 0.0)
    return out


def _frame():
    rng = np.random.default_rng(0)
    H, W = 40, 50
    rgbd = rng.uniform(0, 1, (H, W, 4)).astype(np.float32)
    rgbd[..., 3] = 1.5 + 0.2 * rgbd[..., 3]
    rgbd[5:9, 20:30, 3] = 0.0  # missing depth
    return rgbd


def _keypoints(neck, top):
    kp = np.zeros((14, 2), np.float32)
    kp[FA.NECK], kp[FA.HEAD_TOP] = neck, top
    return kp


@pytest.mark.parametrize("neck, top", [((25.0, 30.0), (25.0, 20.0)),  # the head top up the image
                                       ((20.0, 20.0), (31.0, 23.0)),  # turned towards the right
                                       ((44.0, 35.0), (48.0, 27.0))])  # partly outside the frame
def test_head_crop_against_numpy(neck, top):
    rgbd = _frame()
    neck, top = np.array(neck, np.float32), np.array(top, np.float32)
    got = np.asarray(FA.head_crop(rgbd, _keypoints(neck, top), 12))
    want = _numpy_crop(rgbd, neck, top, 12)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_head_crop_and_facing_of_reject_bad_shapes():
    rgbd, kp = _frame(), _keypoints((25.0, 30.0), (25.0, 20.0))
    with pytest.raises(ValueError, match=r"rgbd must be \[H, W, 4\].*\(40, 50, 3\)"):
        FA.head_crop(rgbd[..., :3], kp)
    with pytest.raises(ValueError, match=r"keypoints must be \[K, 2\] with K >= 14.*\(13, 2\)"):
        FA.head_crop(rgbd, kp[:13])
    with pytest.raises(ValueError, match=r"keypoints must be .*\(14, 3\)"):
        FA.head_crop(rgbd, np.zeros((14, 3)))
    head = _constant_head(0.0)  # crops of 16 px
    with pytest.raises(ValueError, match=r"crops must be \[\.\.\., 16, 16, 5\].*\(2, 32, 32, 5\)"):
        FA.facing_of(head, np.zeros((2, 32, 32, 5), np.float32))
    with pytest.raises(ValueError, match=r"crops must be"):
        FA.facing_of(head, np.zeros((16, 5), np.float32))


def test_head_crop_puts_the_head_top_in_row_0():
    # a bright patch at the head top, to the right of the neck: in the crop it lies a quarter of the
    # side down from the top (the crop spans twice the neck-to-head-top length), in the middle column
    rgbd = np.zeros((60, 60, 4), np.float32)
    rgbd[..., 3] = 2.0
    rgbd[27:34, 42:49, :3] = 1.0
    crop = np.asarray(FA.head_crop(rgbd, _keypoints((15.0, 30.0), (45.0, 30.0)), 16))
    rows, cols = np.nonzero(crop[..., 0] > 0.4)
    assert set(rows) <= {3, 4} and set(cols) <= {7, 8} and len(rows) >= 2, (rows, cols)
    assert np.all(crop[..., 3] == 0) and np.all(crop[..., 4] == 1)  # a flat depth: 0 about its median


def test_head_facing_by_hand():
    T4 = np.tile(np.eye(4, dtype=np.float32), (24, 1, 1))
    # the rest head's forward axis is +z
    assert float(FA.head_facing(T4, [0.0, 0.0, 2.0])) == pytest.approx(1.0)
    assert float(FA.head_facing(T4, [0.0, 1.0, 0.0])) == pytest.approx(0.0, abs=1e-7)
    # the head turned 90 degrees about x: z goes to -y; 60 degrees: cos 60 towards z
    for deg, want in ((90.0, -1.0), (60.0, 0.5)):
        a = np.deg2rad(deg)
        Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]], np.float32)
        Tr = T4.copy()
        Tr[FA.HEAD_JOINT, :3, :3] = Rx
        n = [0.0, 1.0, 0.0] if deg == 90.0 else [0.0, 0.0, 1.0]
        assert float(FA.head_facing(Tr, n)) == pytest.approx(want, abs=1e-6)


def _constant_head(value: float, size: int = 16) -> FA.FacingHead:
    """A FacingNetTiny whose every weight is 0 but the output's bias: it says `value` for any crop."""
    v = M.FacingNetTiny().init(jax.random.PRNGKey(0), jnp.zeros((1, size, size, FA.FACING_CHANNELS)))
    p = jax.tree.map(jnp.zeros_like, v["params"])
    p["output"]["bias"] = jnp.full((1,), np.arctanh(value), jnp.float32)
    return FA.FacingHead(params=p, width=4, size=size)


def test_the_net_and_a_constant_head():
    head = _constant_head(-0.5)
    crops = np.random.default_rng(1).normal(size=(3, 16, 16, FA.FACING_CHANNELS)).astype(np.float32)
    np.testing.assert_allclose(FA.facing_of(head, crops), [-0.5] * 3, atol=1e-6)
    assert FA.facing_of(head, crops[0]).shape == ()
    net = M.FacingNetTiny()
    v = net.init(jax.random.PRNGKey(1), crops)
    out, aux = net.apply(v, crops)
    assert out.shape == (3,) and np.all(np.abs(np.asarray(out)) < 1) and aux["features"].shape == (3, 8)
    with pytest.raises(ValueError, match=r"\[B, P, P, C\]"):
        net.apply(v, crops[0])
    assert float(M.facing_loss(jnp.array([0.5, -1.0]), jnp.array([1.0, -1.0]))) == pytest.approx(0.125)


def test_facing_head_file_errors(tmp_path):
    head = _constant_head(0.25)
    path = FA.save_facing_head(tmp_path / "f.npz", head, {"steps": 3})
    back = FA.load_facing_head(path)
    assert back.width == 4 and back.size == 16
    assert float(FA.facing_of(back, np.zeros((16, 16, 5), np.float32))) == pytest.approx(0.25, abs=1e-6)
    with pytest.raises(FileNotFoundError, match="facing head not found"):
        FA.load_facing_head(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read the facing head"):
        FA.load_facing_head(tmp_path / "junk.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    for name, change, match in (("kind", lambda a, m: m.update(kind="surface_head"), "not a facing head"),
                                ("extra", lambda a, m: a.update({"params/x": np.zeros(2)}), "unexpected"),
                                ("nan", lambda a, m: a["params/output/bias"].fill(np.nan), "non-finite")):
        a, m = {k: v.copy() for k, v in arrays.items()}, dict(meta)
        change(a, m)
        a["meta"] = np.frombuffer(json.dumps(m).encode(), np.uint8)
        np.savez(tmp_path / f"{name}.npz", **a)
        with pytest.raises(ValueError, match=match):
            FA.load_facing_head(tmp_path / f"{name}.npz")


def test_facing_scores_by_hand_and_the_configs_checks():
    pred = np.array([0.9, -0.2, 0.3, 0.1, -0.8])
    truth = np.array([1.0, -0.9, -0.7, 0.2, -0.6])  # the 4th is not clear (|0.2| < 0.5)
    cover = np.array([0, 0, 1, 1, 2])
    s = T.facing_scores(pred, truth, cover)
    assert s["mse"] == pytest.approx(np.mean((pred - truth) ** 2))
    assert s["sign_accuracy"] == pytest.approx(3 / 4)
    assert s["sign_accuracy_uncover"] == 1.0 and s["sign_accuracy_cover1"] == 0.0 and s["sign_accuracy_cover2"] == 1.0
    with pytest.raises(ValueError, match="size"):
        T.FacingConfig(size=4)
    with pytest.raises(ValueError, match="depth_jitter"):
        T.FacingConfig(depth_jitter=1.0)
    with pytest.raises(ValueError, match="variant"):
        T.get_config("huge")
    assert T.get_config("smoke").steps < T.get_config("cpu").steps
