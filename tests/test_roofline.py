"""patient_jax.xla's roofline helpers: the matrix products and convolutions a computation runs,
their counts and FLOPs, against hand-derived values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from patient_jax import xla

DN = ("NHWC", "HWIO", "NHWC")


def _conv(x, w, stride=1, pad="SAME"):
    return lax.conv_general_dilated(x, w, (stride, stride), pad, dimension_numbers=DN)


def test_counts_and_flops_by_hand():
    b, h, w, ci, co = 2, 8, 6, 3, 5

    def f(x, k1, k3, a):
        y = _conv(x, k1)  # 1x1: 2 B H W Ci Co
        y = _conv(y, k3)  # 3x3 same: the taps inside the image only
        z = y.reshape(-1, co)[:4]

        def body(c, _):
            return jnp.tanh(c @ a), None

        z, _ = lax.scan(body, z, None, length=7)
        return jax.jit(lambda u: u @ a)(z)  # through a nested jit: the same dot as the scan's

    ops = xla.matmul_ops(f, jnp.ones((b, h, w, ci)), jnp.ones((1, 1, ci, co)), jnp.ones((3, 3, co, co)),
                         jnp.ones((co, co)))
    assert [o.primitive for o in ops] == ["conv_general_dilated", "conv_general_dilated", "dot_general"]
    assert [o.count for o in ops] == [1, 1, 8]  # the scan's 7 and the nested jit's 1: one distinct dot
    assert ops[0].flops == 2 * b * h * w * ci * co
    # along a dimension of n pixels, a 3-tap window with 1 zero of padding each side has 3n - 2 taps inside
    assert ops[1].flops == 2 * b * (3 * h - 2) * (3 * w - 2) * co * co
    assert ops[2].flops == 2 * 4 * co * co
    assert [a.shape for a in ops[1].avals] == [(b, h, w, co), (3, 3, co, co)]


def test_gradient_ops_are_counted():
    # forward x @ a; backward: the cotangent times a^T (for x) and x^T times it (for a)
    m, k, n = 6, 4, 3
    ops = xla.matmul_ops(jax.grad(lambda x, a: jnp.sum(x @ a), argnums=(0, 1)), jnp.ones((m, k)), jnp.ones((k, n)))
    assert sum(o.count for o in ops) == 3
    assert sum(o.flops * o.count for o in ops) == 3 * 2 * m * k * n


def test_strided_conv_flops_and_timing():
    x, w = jnp.ones((1, 9, 9, 2)), jnp.ones((3, 3, 2, 4))
    (op,) = xla.matmul_ops(lambda x, w: _conv(x, w, 2, ((1, 1), (1, 1))), x, w)
    # 5 outputs per dim, centred on inputs 0, 2, .., 8 of 0..8: the first's left tap and the last's
    # right tap are padding, so 2 + 3 + 3 + 3 + 2 taps inside
    assert op.flops == 2 * (2 + 3 + 3 + 3 + 2) ** 2 * 2 * 4
    (t,) = xla.time_matmul_ops([op], min_time_s=0.0, min_reps=2)
    assert 0 < t < 1.0
    # the op as rebuilt for timing computes what the original did
    xr, wr = np.random.default_rng(0).normal(size=(2,) + x.shape[1:]), np.random.default_rng(1).normal(size=w.shape)
    xr, wr = jnp.asarray(xr[:1], jnp.float32), jnp.asarray(wr, jnp.float32)
    np.testing.assert_allclose(op.fn()(xr, wr), _conv(xr, wr, 2, ((1, 1), (1, 1))), rtol=1e-6, atol=1e-6)


def test_data_dependent_loops_are_refused():
    a = jnp.ones((3, 3))
    with pytest.raises(ValueError, match="while loop"):
        xla.matmul_ops(lambda a: lax.while_loop(lambda c: c[0, 0] < 10, lambda c: c @ a, a), a)
    with pytest.raises(ValueError, match="cond"):
        xla.matmul_ops(lambda a: lax.cond(a[0, 0] > 0, lambda: a @ a, lambda: a), a)
    # a while loop without products is fine
    assert xla.matmul_ops(lambda a: lax.while_loop(lambda c: c[0, 0] < 10, lambda c: c + 1, a), a) == []
