"""Architectures: parameter counts against the published figures, output shapes of
every config (shape-only tracing, nothing compiled), errors at the boundary."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from patient_jax import models as M


def count(module, *inputs, **kw):
    v = jax.eval_shape(lambda *xs: module.init(jax.random.key(0), *xs, **kw), *inputs)
    return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(v["params"])), v


def spec(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def test_hrnet_w32_parameter_count():
    n, _ = count(M.HRNetW32(num_joints=17), spec(1, 256, 192, 3))
    assert abs(n - 28.5e6) / 28.5e6 < 0.005, n  # REFERENCE.md: 28.5 M with 17 joints


def test_resnet_parameter_counts_equal_torchvision():
    # torchvision: resnet18 11,689,512 and resnet50 25,557,032 parameters with the
    # 1000-class fc (512*1000+1000 and 2048*1000+1000 of them)
    n18, _ = count(M.ResNet18(), spec(1, 224, 224, 3))
    n50, _ = count(M.ResNet50(), spec(1, 224, 224, 3))
    assert abs(n18 - (11_689_512 - 513_000)) / 11.18e6 < 1e-3, n18
    assert abs(n50 - (25_557_032 - 2_049_000)) / 23.51e6 < 1e-3, n50


def test_simple_baseline_parameter_count():
    # SimpleBaseline ResNet-50, 17 joints: 34.0 M (Xiao et al., Table 2 / model zoo)
    n, _ = count(M.PoseResNet(M.ResNet50(), num_joints=17), spec(1, 256, 192, 3))
    assert abs(n - 34.0e6) / 34.0e6 < 0.005, n


@pytest.mark.parametrize("variant,width", [(M.HRNetW18, 18), (M.HRNetW32, 32), (M.HRNetW48, 48), (M.HRNetTiny, 8)])
@pytest.mark.parametrize("cin", [1, 3])
def test_hrnet_shapes(variant, width, cin):
    m = variant(num_joints=14)
    _, v = count(m, spec(2, 256, 192, cin))
    hm, aux = jax.eval_shape(lambda v, x: m.apply(v, x), v, spec(2, 256, 192, cin))
    assert hm.shape == (2, 64, 48, 14)
    assert aux["features"].shape == (2, 64, 48, width)
    assert [b.shape for b in aux["branches"]] == [(2, 64 // 2 ** i, 48 // 2 ** i, width * 2 ** i) for i in range(4)]
    assert aux["pooled"].shape == (2, 15 * width)
    assert v["params"]["stem1"]["conv"]["kernel"].shape == (3, 3, cin, 64 if variant is not M.HRNetTiny else 16)


@pytest.mark.parametrize("variant,feat", [(M.ResNet18, 512), (M.ResNet34, 512), (M.ResNet50, 2048), (M.ResNetTiny, 64)])
def test_resnet_shapes(variant, feat):
    m = variant()
    _, v = count(m, spec(2, 64, 64, 14))
    out, aux = jax.eval_shape(lambda v, x: m.apply(v, x), v, spec(2, 64, 64, 14))
    assert out.shape == (2, 2, 2, feat) and aux["pooled"].shape == (2, feat)
    pose = M.PoseResNet(variant(), num_joints=14)
    _, v = count(pose, spec(2, 256, 192, 3))
    hm, _ = jax.eval_shape(lambda v, x: pose.apply(v, x), v, spec(2, 256, 192, 3))
    assert hm.shape == (2, 64, 48, 14)


def test_regressor_and_simsiam_and_fusion_shapes():
    reg = M.MeshRegressor()
    n, v = count(reg, spec(2, 64, 64, 15))  # 14 heatmaps + a depth crop
    out, aux = jax.eval_shape(lambda v, x: reg.apply(v, x), v, spec(2, 64, 64, 15))
    assert out["rotmat"].shape == (2, 24, 3, 3) and out["pose"].shape == (2, 72)
    assert out["betas"].shape == (2, 10) and out["cam"].shape == (2, 3) and len(aux["iterations"]) == 3
    ss = M.SimSiam(M.ResNet18())
    _, v = count(ss, spec(2, 64, 64, 1), spec(2, 64, 64, 1))
    o, _ = jax.eval_shape(lambda v, a, b: ss.apply(v, a, b, mutable=["batch_stats"])[0], v, spec(2, 64, 64, 1),
                          spec(2, 64, 64, 1))
    assert {k: a.shape for k, a in o.items()} == {k: (2, 2048) for k in ("p1", "p2", "z1", "z2")}
    assert v["params"]["pred_fc1"]["kernel"].shape == (2048, 512)
    assert "scale" not in v["params"].get("proj_bn3", {})  # the last projector BN has no affine
    net = M.RGBDKeypointNet(M.HRNetW32(num_joints=14), M.HRNetW32(num_joints=14), M.AttentiveFusion())
    _, v = count(net, spec(1, 256, 256, 3), spec(1, 256, 256, 1))
    fused, aux = jax.eval_shape(lambda v, a, b: net.apply(v, a, b), v, spec(1, 256, 256, 3), spec(1, 256, 256, 1))
    assert fused.shape == (1, 64, 64, 14) and aux["score"].shape == (1,)
    assert aux["attention"]["rgb_to_depth"].shape == (1, 4, 64, 64)


def test_boundary_errors():
    # the checks run at trace time: eval_shape reaches them without compiling anything
    m = M.HRNetTiny()
    with pytest.raises(ValueError, match="multiples of 32"):
        jax.eval_shape(m.init, jax.random.key(0), jnp.zeros((1, 100, 64, 3)))
    with pytest.raises(ValueError, match=r"\[B, H, W, C\]"):
        jax.eval_shape(m.init, jax.random.key(0), jnp.zeros((64, 64, 3)))
    with pytest.raises(ValueError, match="multiples of 32"):
        jax.eval_shape(M.ResNet18().init, jax.random.key(0), jnp.zeros((1, 60, 64, 3)))
    with pytest.raises(ValueError, match="init_pose"):
        jax.eval_shape(M.MeshRegressorTiny(init_pose=((0.0, 0.0, 0.0),)).init, jax.random.key(0),
                       jnp.zeros((1, 64, 64, 14)))
    fus = M.AttentiveFusionTiny()
    with pytest.raises(ValueError, match="multiple of grid"):
        jax.eval_shape(fus.init, jax.random.key(0), jnp.zeros((1, 10, 10, 8)), jnp.zeros((1, 10, 10, 8)),
                       jnp.zeros((1, 10, 10, 14)), jnp.zeros((1, 10, 10, 14)))
    with pytest.raises(ValueError, match="heatmaps"):
        jax.eval_shape(fus.init, jax.random.key(0), jnp.zeros((1, 16, 16, 8)), jnp.zeros((1, 16, 16, 8)),
                       jnp.zeros((1, 16, 16, 14)), jnp.zeros((1, 16, 16, 13)))
    with pytest.raises(ValueError, match="impl"):
        M.conv2d(jnp.zeros((1, 8, 8, 2)), jnp.zeros((3, 3, 2, 2)), impl="winograd")
