"""Models in use: a few optimisation steps reduce SimpleBaseline's loss on a fixed tiny
batch (HRNet, SimSiam, the fusion classifier and the regressor learn in
test_experiments_*.py, through the training loop, over 200 steps); fusion with the
classifier forced to 0 or 1; bfloat16 compute; the weight loader's report; the
regressor's outputs in SMPL; depth augmentations.

Inits and applies are jitted: run eagerly, every layer's ops compile one by one, which
costs more than one compile of the whole."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import smpl
from patient_jax import models as M
from patient_jax.xla import init_variables, jit
from smpl.rotations import axis_angle_to_matrix


def fit(model, variables, inputs, loss_of_output, steps=8, lr=3e-3, rngs=("dropout",)):
    """Adam steps on one batch; returns the losses (first and after each step)."""
    params = variables["params"]
    extra = {k: v for k, v in variables.items() if k != "params"}
    tx = optax.adam(lr)

    def loss_fn(params, extra, key):
        (out, aux), upd = model.apply({"params": params, **extra}, *inputs, train=True, mutable=list(extra),
                                      rngs={r: key for r in rngs})
        return loss_of_output(out, aux), upd

    @jit
    def step(params, extra, opt, key):
        (loss, upd), g = jax.value_and_grad(loss_fn, has_aux=True)(params, extra, key)
        u, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, u), {**extra, **upd}, opt, loss

    opt = tx.init(params)
    losses = []
    for i in range(steps):
        params, extra, opt, loss = step(params, extra, opt, jax.random.key(i))
        losses.append(float(loss))
    return losses


def heatmap_batch(key, B, size, K=14):
    xy = jax.random.uniform(key, (B, K, 2), minval=3, maxval=size - 4)
    g = jnp.arange(size, dtype=jnp.float32)
    return jnp.exp(-((g[None, None, :, None] - xy[:, None, None, :, 0]) ** 2
                     + (g[None, :, None, None] - xy[:, None, None, :, 1]) ** 2) / 8.0)


def init(model, *args, rngs=None):
    k = jax.random.key(1)
    return init_variables(model, rngs(k) if rngs else k, *args)


_APPLY = {}


def apply(model, variables, *args, **kw):
    """model.apply jitted once per model and keyword set (calls with new values reuse the compile)."""
    key = (model, tuple(sorted((k, v if not isinstance(v, list) else tuple(v)) for k, v in kw.items())))
    if key not in _APPLY:
        _APPLY[key] = jax.jit(lambda v, *a: model.apply(v, *a, **kw))
    return _APPLY[key](variables, *args)


def random_variables(model, *args, seed=0):
    """A variables tree of the init's names and shapes, filled with seeded normals: built from
    `jax.eval_shape` (nothing compiles), for tests that only move parameters around."""
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), *args))
    rs = np.random.default_rng(seed)
    return jax.tree.map(lambda s: rs.normal(size=s.shape).astype(s.dtype), shapes)


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_simple_baseline_fits_a_batch():
    k1, k2 = jax.random.split(jax.random.key(0))
    x = jax.random.uniform(k1, (4, 64, 64, 1))
    target = heatmap_batch(k2, 4, 16)
    model = M.PoseResNet(M.ResNetTiny(), num_joints=14, deconv_width=16)
    losses = fit(model, init(model, x), (x,), lambda out, aux: jnp.mean((out - target) ** 2), steps=10)
    assert losses[-1] < 0.7 * losses[0], losses


def test_fusion_forced_scores_select_a_branch():
    ks = jax.random.split(jax.random.key(0), 5)
    fr, fd = jax.random.normal(ks[0], (4, 16, 16, 8)), jax.random.normal(ks[1], (4, 16, 16, 8))
    hr, hd = heatmap_batch(ks[2], 4, 16), heatmap_batch(ks[3], 4, 16)
    fus = M.AttentiveFusionTiny()
    params = init(fus, fr, fd, hr, hd)["params"]
    # the classifier forced to s = 1 (0): its last layer's kernel 0, bias +-200
    # (sigmoid(+-200) is exactly 1 and 0 in float32)
    for bias, expect in ((200.0, hr), (-200.0, hd)):
        p = jax.tree.map(lambda a: a, params)
        p["cls2"] = {"kernel": jnp.zeros_like(p["cls2"]["kernel"]), "bias": jnp.full((1,), bias)}
        fused, aux = apply(fus, {"params": p}, fr, fd, hr, hd)
        np.testing.assert_array_equal(np.asarray(aux["score"]), 1.0 if bias > 0 else 0.0)
        np.testing.assert_array_equal(np.asarray(fused), np.asarray(expect))
    fused, aux = apply(fus, {"params": params}, fr, fd, hr, hd, score=0.25)
    np.testing.assert_allclose(np.asarray(fused), 0.25 * np.asarray(hr) + 0.75 * np.asarray(hd), rtol=1e-6)
    for name in ("rgb_self", "depth_self", "rgb_to_depth", "depth_to_rgb"):
        w = np.asarray(aux["attention"][name])
        np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-5)  # rows of attention weights sum to 1
    # with stop_gradient (default) the features get no gradient
    g = jax.jit(jax.grad(lambda f: fus.apply({"params": params}, f, fd, hr, hd)[1]["logit"].sum()))(fr)
    assert not np.any(np.asarray(g))


def test_mesh_regressor_starts_at_the_mean_and_feeds_smpl(small_model):
    k1, k2 = jax.random.split(jax.random.key(0))
    x = heatmap_batch(k1, 4, 64)
    reg = M.MeshRegressorTiny()
    v = init(reg, x, rngs=lambda k: {"params": k, "dropout": jax.random.fold_in(k, 1)})
    out0, aux0 = apply(reg, v, x)
    # starts at the mean: identity joints, root pi about x, zero betas, cam (0.9, 0, 0)
    mean_rot = np.asarray(axis_angle_to_matrix(jnp.asarray(M.default_init_pose())))
    np.testing.assert_allclose(np.asarray(out0["rotmat"][0]), mean_rot, atol=0.05)
    np.testing.assert_allclose(np.asarray(out0["cam"][0]), [0.9, 0, 0], atol=0.05)
    assert len(aux0["iterations"]) == reg.num_iters
    # a trained-looking state: the decoder moved off its zero init
    v = jax.tree.map(lambda a: a, v)
    v["params"]["decoder"]["kernel"] = 0.05 * jax.random.normal(k2, v["params"]["decoder"]["kernel"].shape)
    out, _ = apply(reg, v, x)
    assert np.abs(np.asarray(out["rotmat"]) - np.asarray(out0["rotmat"])).max() > 1e-3
    R = np.asarray(out["rotmat"])
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(axis_angle_to_matrix(out["pose"].reshape(4, 24, 3))), R, atol=1e-4)
    a = smpl.forward(small_model, out["betas"], out["pose"])
    b = smpl.forward(small_model, out["betas"], out["rotmat"])
    np.testing.assert_allclose(np.asarray(a.vertices), np.asarray(b.vertices), atol=1e-4)


def test_bfloat16_compute_keeps_float32_params():
    # HRNet-micro (stem, stage 1, a two-branch stage with its fuse layers: every layer kind)
    x = jax.random.uniform(jax.random.key(0), (2, 32, 32, 3))
    f32 = M.hrnet("micro", num_joints=14)
    bf16 = M.hrnet("micro", num_joints=14, dtype=jnp.bfloat16)
    v = init(f32, x)
    v_bf = jax.eval_shape(lambda: bf16.init(jax.random.key(1), x))
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(v_bf))
    # one train-mode pass (so batch norm normalises), same parameters
    (h32, _), _ = apply(f32, v, x, train=True, mutable=["batch_stats"])
    (h16, _), _ = apply(bf16, v, x, train=True, mutable=["batch_stats"])
    assert h16.dtype == jnp.bfloat16 and h32.dtype == jnp.float32
    rel = float(jnp.linalg.norm(h16.astype(jnp.float32) - h32) / jnp.linalg.norm(h32))
    # bf16 keeps 8 mantissa bits: through HRNet's random conv + BN layers that is a few percent
    # relative difference; a wrong dtype path (float16 overflow, BN in bf16) is far above
    assert rel < 0.1, rel
    # dtypes follow from the trace alone (eval_shape compiles nothing)
    reg = M.MeshRegressorTiny(dtype=jnp.bfloat16)
    x14 = jnp.zeros((2, 64, 64, 14))
    rv = jax.eval_shape(lambda: reg.init({"params": jax.random.key(0), "dropout": jax.random.key(1)}, x14))
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(rv))
    out, _ = jax.eval_shape(lambda v: reg.apply(v, x14), rv)
    assert out["rotmat"].dtype == jnp.float32  # the IEF state and rotations stay float32


def test_transfer_simsiam_backbone_into_depth_branch():
    x = jnp.ones((2, 64, 64, 1))
    ss = M.SimSiam(M.HRNetTiny(num_joints=0), dim=16, pred_dim=8)
    src = random_variables(ss, x, x, seed=1)  # the init's tree; values distinguishable from dst's
    net = M.RGBDKeypointNet(M.HRNetTiny(num_joints=14), M.HRNetTiny(num_joints=14), M.AttentiveFusionTiny())
    dst = random_variables(net, jnp.ones((2, 64, 64, 3)), x, seed=2)
    new, rep = M.transfer_params(src, dst, "backbone", "depth")
    fsrc, fdst, fnew = M.flatten_variables(src), M.flatten_variables(dst), M.flatten_variables(new)
    backbone = {k for k in fsrc if k[1].startswith("backbone/")}
    assert len(rep.matched) == len(backbone) and not rep.shape_mismatch
    for col, name in backbone:
        np.testing.assert_array_equal(np.asarray(fnew[(col, "depth/" + name[len("backbone/"):])]),
                                      np.asarray(fsrc[(col, name)]))
    assert sorted(rep.skipped) == sorted(f"{c}/{n}" for c, n in fsrc if not n.startswith("backbone/"))
    assert set(rep.missing) == {f"{c}/{n}" for c, n in fdst if not n.startswith("depth/") or "/head/" in n + "/"}
    assert any(m.startswith("params/depth/head") for m in rep.missing)
    for c, n in fdst:  # what was not matched is left as it was
        if f"{c}/{n}" in rep.missing:
            np.testing.assert_array_equal(np.asarray(fnew[(c, n)]), np.asarray(fdst[(c, n)]))
    assert "matched" in str(rep) and "params/fusion" in str(rep)
    # an RGB backbone into the depth branch: the stem's input channels differ
    rgb_src = random_variables(M.SimSiam(M.HRNetTiny(num_joints=0), dim=16, pred_dim=8), jnp.ones((2, 64, 64, 3)),
                               jnp.ones((2, 64, 64, 3)))
    _, rep2 = M.transfer_params(rgb_src, dst, "backbone", "depth")
    assert rep2.shape_mismatch == [("params/depth/stem1/conv/kernel", (3, 3, 3, 16), (3, 3, 1, 16))]
    with pytest.raises(ValueError, match="strict"):
        M.transfer_params(rgb_src, dst, "backbone", "depth", strict=True)
    bad = jax.tree.map(lambda a: a, src)
    bad["params"]["backbone"]["stem1"]["conv"]["kernel"] = jnp.full((3, 3, 1, 16), jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        M.transfer_params(bad, dst, "backbone", "depth")
    with pytest.raises(ValueError, match="variables dict"):
        M.transfer_params([1, 2], dst)


def test_transfer_widens_a_stem_to_more_input_channels():
    """`widen_inputs`: a 1-channel detector into a 2-channel one computes the same heatmaps
    whatever the new channel holds (its weights start at 0); the source network is the reference."""
    x = jax.random.normal(jax.random.key(3), (2, 64, 64, 1))
    extra = jax.random.uniform(jax.random.key(4), (2, 64, 64, 1))
    net = M.HRNetTiny(num_joints=14)
    src = init_variables(net, jax.random.key(1), x)  # jitted (op by op, HRNet compiles each op apart)
    dst = init_variables(net, jax.random.key(2), jnp.concatenate([x, extra], -1))
    new, rep = M.transfer_params(src, dst, widen_inputs=True)
    assert rep.widened == [("params/stem1/conv/kernel", (3, 3, 1, 16), (3, 3, 2, 16))] and not rep.shape_mismatch
    assert not rep.missing and "widened" in str(rep)
    apply = jit(net.apply)
    want, _ = apply(src, x)
    got, _ = apply(new, jnp.concatenate([x, extra], -1))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    _, plain = M.transfer_params(src, dst)  # without it, the stem is a mismatch left as it was
    assert plain.shape_mismatch == rep.widened and not plain.widened


def test_depth_augmentations():
    rng = np.random.default_rng(0)
    d = rng.uniform(1.5, 2.5, (32, 48)).astype(np.float32)
    d[rng.uniform(size=d.shape) < 0.1] = 0.0
    cfg = M.DepthAugConfig()
    a1 = M.augment_depth_batch(jax.random.key(0), jnp.stack([d, d]), cfg)
    a2 = M.augment_depth_batch(jax.random.key(0), jnp.stack([d, d]), cfg)
    assert a1.shape == (2, 32, 48, 1)
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))  # same key, same views
    assert not np.array_equal(np.asarray(a1[0]), np.asarray(a1[1]))  # one key per example
    assert np.all(np.asarray(a1) >= 0)
    # identity crop + flip only: the mirrored image, holes kept exactly
    flip = M.DepthAugConfig(crop_scale=(1.0, 1.0), crop_ratio=(1.5, 1.5), flip_prob=1.0, scale_range=(1, 1),
                            offset_range=(0, 0), noise_prob=0, blur_prob=0, erase_prob=0, hole_prob=0)
    f = np.asarray(M.augment_depth(jax.random.key(3), d, flip))[..., 0]
    np.testing.assert_allclose(f, d[:, ::-1], atol=1e-5)
    # depth scale and offset act on valid pixels only
    so = M.DepthAugConfig(crop_scale=(1.0, 1.0), crop_ratio=(1.5, 1.5), flip_prob=0.0, scale_range=(1.1, 1.1),
                          offset_range=(0.05, 0.05), noise_prob=0, blur_prob=0, erase_prob=0, hole_prob=0)
    g = np.asarray(M.augment_depth(jax.random.key(4), d[..., None], so))[..., 0]
    np.testing.assert_allclose(g, np.where(d > 0, d * 1.1 + 0.05, 0.0), atol=1e-5)
    # erasing everything / dropping all pixels leaves nothing
    er = M.DepthAugConfig(erase_prob=1.0, erase_area=(1.0, 1.0))
    assert float(jnp.mean(M.augment_depth(jax.random.key(5), d, er) == 0)) > 0.3
    out = M.augment_depth(jax.random.key(6), d, M.DepthAugConfig(out_size=(16, 16)))
    assert out.shape == (16, 16, 1)
    with pytest.raises(ValueError, match="depth"):
        M.augment_depth(jax.random.key(0), jnp.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="flip_prob"):
        M.DepthAugConfig(flip_prob=1.5)
