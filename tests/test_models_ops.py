"""Numerics of the building blocks against independent references (numpy,
`lax.conv_general_dilated`, `nn.max_pool`, plain autodiff)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from patient_jax import models as M
from patient_jax.models.layers import max_pool3x3s2


def np_conv(x, w, s):
    """Direct numpy convolution, padding k // 2 (PyTorch)."""
    k = w.shape[0]
    p = k // 2
    xp = np.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    B, H, W, _ = x.shape
    ho, wo = (H + 2 * p - k) // s + 1, (W + 2 * p - k) // s + 1
    out = np.zeros((B, ho, wo, w.shape[-1]))
    for i in range(k):
        for j in range(k):
            patch = xp[:, i: i + (ho - 1) * s + 1: s, j: j + (wo - 1) * s + 1: s, :]
            out += patch @ w[i, j]
    return out


@pytest.mark.parametrize("k,s,hw", [(3, 1, 8), (3, 2, 8), (1, 1, 6), (1, 2, 6), (7, 2, 16), (3, 1, 2), (3, 2, 4)])
def test_conv2d_matches_numpy_both_impls(rng, k, s, hw):
    x = rng.normal(size=(2, hw, hw, 3)).astype(np.float32)
    w = rng.normal(size=(k, k, 3, 5)).astype(np.float32)
    ref = np_conv(x.astype(np.float64), w.astype(np.float64), s)
    for impl in ("lax", "dot", "auto"):
        y = np.asarray(M.conv2d(jnp.asarray(x), jnp.asarray(w), s, impl))
        np.testing.assert_allclose(y, ref, atol=1e-4, rtol=1e-4, err_msg=impl)


def test_conv2d_gradients_agree(rng):
    x = jnp.asarray(rng.normal(size=(2, 4, 4, 6)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(3, 3, 6, 4)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(2, 4, 4, 4)).astype(np.float32))
    grads = {impl: jax.vjp(lambda x, w: M.conv2d(x, w, 1, impl), x, w)[1](g) for impl in ("lax", "dot")}
    for a, b in zip(grads["lax"], grads["dot"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4, rtol=1e-4)


def test_max_pool_matches_flax(rng):
    x = jnp.asarray(rng.normal(size=(2, 9, 8, 3)).astype(np.float32))
    ref = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    np.testing.assert_array_equal(np.asarray(max_pool3x3s2(x)), np.asarray(ref))


def _plain_bn(x, scale, bias, eps=1e-5):
    m = x.mean((0, 1, 2))
    v = ((x - m) ** 2).mean((0, 1, 2))
    return (x - m) / jnp.sqrt(v + eps) * scale + bias


def test_batch_norm_train_matches_numpy_and_autodiff(rng):
    x = rng.normal(2.0, 3.0, size=(4, 5, 6, 3)).astype(np.float32)
    bn = M.BatchNorm(use_running_average=False)
    v = bn.init(jax.random.key(0), jnp.asarray(x))
    params = {"scale": jnp.asarray([1.5, -0.5, 2.0]), "bias": jnp.asarray([0.1, 0.2, -0.3])}
    y, upd = bn.apply({"params": params, "batch_stats": v["batch_stats"]}, jnp.asarray(x), mutable=["batch_stats"])
    x64 = x.astype(np.float64)
    mean, var = x64.mean((0, 1, 2)), x64.var((0, 1, 2))
    ref = (x64 - mean) / np.sqrt(var + 1e-5) * np.asarray(params["scale"]) + np.asarray(params["bias"])
    np.testing.assert_allclose(np.asarray(y), ref, atol=2e-5, rtol=1e-4)
    n = x.size // 3  # PyTorch: running var is the unbiased estimate, momentum 0.1
    np.testing.assert_allclose(np.asarray(upd["batch_stats"]["mean"]), 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(upd["batch_stats"]["var"]), 0.9 + 0.1 * var * n / (n - 1), rtol=1e-5)
    # gradients of the custom backward pass vs autodiff of the plain formula
    g = jnp.asarray(rng.normal(size=x.shape).astype(np.float32))
    f = lambda p, x: bn.apply({"params": p, "batch_stats": v["batch_stats"]}, x, mutable=["batch_stats"])[0]  # noqa
    ours = jax.vjp(f, params, jnp.asarray(x))[1](g)
    plain = jax.vjp(lambda p, x: _plain_bn(x, p["scale"], p["bias"]), params, jnp.asarray(x))[1](g)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(plain)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-4, rtol=2e-4)
    # inference uses the running averages
    y_eval = M.BatchNorm(use_running_average=True).apply({"params": params, "batch_stats": upd["batch_stats"]},
                                                         jnp.asarray(x))
    rm, rv = np.asarray(upd["batch_stats"]["mean"]), np.asarray(upd["batch_stats"]["var"])
    np.testing.assert_allclose(np.asarray(y_eval), (x64 - rm) / np.sqrt(rv + 1e-5) * np.asarray(params["scale"])
                               + np.asarray(params["bias"]), atol=1e-4, rtol=1e-4)


def np_gaussian(xy, size, sigma=2.0):
    g = np.arange(size)
    return np.exp(-((g[None, :, None] - xy[:, 0]) ** 2 + (g[:, None, None] - xy[:, 1]) ** 2) / (2 * sigma ** 2))


def test_decoding_subpixel_accuracy(rng):
    xy = rng.uniform(4.0, 59.0, size=(300, 2))
    hm = np.stack([np_gaussian(xy[i:i + 1], 64)[..., 0] for i in range(300)], -1)[None]  # [1, 64, 64, 300]
    hm = jnp.asarray(hm, jnp.float32)
    dark, conf = jax.jit(lambda h: M.decode_heatmaps(h, "dark"))(hm)
    arg, _ = jax.jit(lambda h: M.decode_heatmaps(h, "argmax"))(hm)
    assert np.abs(np.asarray(dark[0]) - xy).max() <= 0.05
    assert np.abs(np.asarray(arg[0]) - xy).max() <= 0.3
    assert np.abs(np.asarray(arg[0]) - xy).max() > 0.1  # the quarter shift alone is coarser
    np.testing.assert_allclose(np.asarray(conf), hm.reshape(-1, 300).max(0)[None], rtol=1e-6)


def test_decoding_batched_border_and_errors():
    hm = jnp.zeros((2, 3, 16, 16, 2)).at[0, 1, 0, 5, 1].set(1.0)  # peak on the top border
    coords, conf = M.decode_heatmaps(hm)
    assert coords.shape == (2, 3, 2, 2) and conf.shape == (2, 3, 2)
    np.testing.assert_allclose(np.asarray(coords[0, 1, 1]), [5.0, 0.0])
    with pytest.raises(ValueError, match="method"):
        M.decode_heatmaps(hm, "soft-argmax")
    with pytest.raises(ValueError, match=r"\[\.\.\., H, W, K\]"):
        M.decode_heatmaps(jnp.zeros((16, 16)))


def test_peak_mass_against_a_numpy_window_sum(rng):
    """predict's keypoint confidence: the largest 3 x 3 window's share of each map's mass,
    against explicit loops (windows cut at the border); an empty map scores 0."""
    hm = rng.uniform(0, 1, (2, 3, 9, 7, 4)).astype(np.float32) ** 4
    hm[0, 1, :, :, 2] = 0.0
    hm[1, 2, 0, 0, 3] = 50.0  # a corner peak: its window holds 4 px
    got = np.asarray(M.peak_mass(jnp.asarray(hm)))
    want = np.zeros((2, 3, 4))
    for idx in np.ndindex(2, 3, 4):
        m = hm[idx[0], idx[1], :, :, idx[2]].astype(np.float64)
        tot = m.sum()
        if tot == 0:
            continue
        best = max(m[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].sum() for i in range(9) for j in range(7))
        want[idx] = best / tot
    assert got.shape == (2, 3, 4)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert want[0, 1, 2] == 0 and want[1, 2, 3] > 0.5
    with pytest.raises(ValueError, match=r"peak_mass: expected heatmaps \[\.\.\., H, W, K\]"):
        M.peak_mass(jnp.zeros((16, 16)))


def test_heatmap_to_image_inverts_the_dataset_crop():
    # patient_jax.datasets.crop_example: crop px = (x - x0) * s - 0.5, s = size / side
    x0, y0, side, size, hm = 40.0, 25.0, 200.0, 256, 64
    img = np.array([[100.0, 80.0], [41.3, 220.9]])
    s = size / side
    crop = (img - [x0, y0]) * s - 0.5
    heat = (crop + 0.5) * hm / size - 0.5
    back = M.heatmap_to_image(jnp.asarray(heat), jnp.asarray([x0, y0, side]), hm)
    np.testing.assert_allclose(np.asarray(back), img, atol=1e-4)
    with pytest.raises(ValueError, match="box"):
        M.heatmap_to_image(jnp.zeros((3, 2)), jnp.zeros((2,)), 64)


def test_simsiam_loss_hand_value_and_stop_gradient():
    p1, p2 = jnp.array([[1.0, 0.0]]), jnp.array([[0.0, 2.0]])
    z1, z2 = jnp.array([[1.0, 1.0]]), jnp.array([[3.0, 0.0]])
    # cos(p1, z2) = 1, cos(p2, z1) = 1/sqrt(2)
    assert float(M.simsiam_loss(p1, p2, z1, z2)) == pytest.approx(-0.5 * (1 + 2 ** -0.5), abs=1e-6)
    gz1, gz2 = jax.grad(lambda a, b: M.simsiam_loss(p1, p2, a, b), argnums=(0, 1))(z1, z2)
    assert not np.any(np.asarray(gz1)) and not np.any(np.asarray(gz2))
    gp1 = jax.grad(lambda a: M.simsiam_loss(a, p2, z1, z2))(jnp.array([[1.0, 1.0]]))
    # d/dp (-1/2 cos(p, z2)) at p = (1, 1), z2 = (3, 0): -1/2 (z/|p||z| - (p.z) p / |p|^3 |z|)
    p, z = np.array([1.0, 1.0]), np.array([3.0, 0.0])
    ref = -0.5 * (z / (np.linalg.norm(p) * np.linalg.norm(z)) - p.dot(z) * p / (np.linalg.norm(p) ** 3 * 3.0))
    np.testing.assert_allclose(np.asarray(gp1[0]), ref, atol=1e-6)
    with pytest.raises(ValueError, match="one shape"):
        M.simsiam_loss(p1, p2, z1, jnp.zeros((2, 2)))


def test_fusion_labels_and_loss():
    t = jnp.zeros((2, 3, 2))
    rgb = jnp.array([[[1.0, 0], [0, 0], [9, 0]], [[3.0, 0], [3, 0], [0, 0]]])
    dep = jnp.array([[[2.0, 0], [2, 0], [0, 0]], [[1.0, 0], [1, 0], [0, 0]]])
    vis = jnp.array([[1.0, 1, 0], [1, 1, 1]])  # the third joint of example 0 is not counted
    np.testing.assert_array_equal(np.asarray(M.fusion_labels(rgb, dep, t, vis)), [1.0, 0.0])
    logit, lab = jnp.array([0.3, -1.2]), jnp.array([1.0, 0.0])
    # -log(sigmoid(0.3)) and -log(1 - sigmoid(-1.2)) = log(1 + e^-0.3), log(1 + e^-1.2)
    ref = np.mean([np.log1p(np.exp(-0.3)), np.log1p(np.exp(-1.2))])
    assert float(M.fusion_loss(logit, lab)) == pytest.approx(ref, rel=1e-6)
    with pytest.raises(ValueError, match="visible"):
        M.fusion_labels(rgb, dep, t, vis[:, :2])


def test_weak_perspective_to_translation():
    t = M.weak_perspective_to_translation(jnp.array([0.8, 0.1, -0.2]), focal=5000.0, size=224.0)
    np.testing.assert_allclose(np.asarray(t), [0.1, -0.2, 2 * 5000.0 / (224.0 * 0.8)], rtol=1e-6)
    with pytest.raises(ValueError, match="cam"):
        M.weak_perspective_to_translation(jnp.zeros((2,)), 1.0, 1.0)


def test_xla_jit_options_and_results():
    from patient_jax import xla

    assert xla.compiler_options("cpu")["xla_cpu_opt_preset"] == "CPU_OPT_PRESET_FAST_COMPILE"
    assert xla.compiler_options("gpu") is None
    f = lambda x: jnp.tanh(x) @ x.T  # noqa: E731
    x = jnp.arange(12.0).reshape(3, 4) / 10
    np.testing.assert_allclose(np.asarray(xla.jit(f)(x)), np.asarray(jax.jit(f)(x)), rtol=1e-6)
    # under jax.grad and an outer jit (compiler options are for the top level only): the analytic gradient
    g = lambda x: jnp.sum(jnp.sin(x) ** 2)  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.grad(xla.jit(g))(x)), np.sin(2 * np.asarray(x)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(xla.jit(lambda y: xla.jit(g)(y) + 1.0)(x)),
                               np.sum(np.sin(np.asarray(x)) ** 2) + 1.0, rtol=1e-5)


def test_heatmap_cross_entropy_against_numpy_and_the_softmax_head():
    from patient_jax.train.losses import heatmap_cross_entropy

    rng = np.random.default_rng(1)
    z = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
    t = rng.random((2, 5, 6, 3)).astype(np.float32)
    w = np.array([[1, 0, 1], [1, 1, 0.5]], np.float32)
    zf = z.reshape(2, 30, 3)
    logp = zf - np.log(np.exp(zf).sum(1, keepdims=True))
    q = t.reshape(2, 30, 3) / t.reshape(2, 30, 3).sum(1, keepdims=True)
    want = np.mean(w * -(q * logp).sum(1))
    np.testing.assert_allclose(float(heatmap_cross_entropy(z, t, w)), want, rtol=1e-5)
    # the minimum over logits is at log(q): the entropy of q
    ent = np.mean(-(q * np.log(q)).sum(1))
    np.testing.assert_allclose(float(heatmap_cross_entropy(np.log(t), t)), ent, rtol=1e-5)
    with pytest.raises(ValueError, match="one shape"):
        heatmap_cross_entropy(z, t[:1])
    with pytest.raises(ValueError, match="weights must be"):
        heatmap_cross_entropy(z, t, w[:, :2])
