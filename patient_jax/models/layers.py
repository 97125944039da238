"""Building blocks shared by the networks: conv + batch norm, residual blocks.

Letters: B batch, H/W height/width, C channels. Images are NHWC `[B, H, W, C]`.

Conventions (chosen so that PyTorch checkpoints map one to one):
- convolutions pad explicitly by `kernel // 2` on every side (PyTorch's
  `padding=k // 2`), not XLA's asymmetric 'SAME' for strided convs;
- batch norm: epsilon 1e-5, running-average momentum 0.9 (PyTorch 0.1);
- `dtype` is the compute dtype (e.g. `jnp.bfloat16`); parameters and batch
  statistics stay float32.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

__all__ = ["BatchNorm", "Conv", "ConvBN", "BasicBlock", "Bottleneck", "batch_norm", "conv", "conv2d", "max_pool3x3s2"]

_DN = ("NHWC", "HWIO", "NHWC")


def _patches(x: jax.Array, k: int, strides: int, pad: int) -> jax.Array:
    """`[B, H, W, C]` -> `[B, Ho, Wo, k*k*C]` (kernel row, kernel column, channel)."""
    b, h, wd, c = x.shape
    ho, wo = (h + 2 * pad - k) // strides + 1, (wd + 2 * pad - k) // strides + 1
    if pad:
        x = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    cols = [jax.lax.slice(x, (0, i, j, 0), (b, i + (ho - 1) * strides + 1, j + (wo - 1) * strides + 1, c),
                          (1, strides, strides, 1)) for i in range(k) for j in range(k)]
    return jnp.concatenate(cols, -1) if len(cols) > 1 else cols[0]


def _patch_product(x: jax.Array, w: jax.Array, strides: int, pad: int) -> tuple[jax.Array, jax.Array]:
    """(output `[B, Ho, Wo, C']`, patches `[B*Ho*Wo, k*k*C]`): one matrix product over explicit patches."""
    k, c = w.shape[0], x.shape[-1]
    p = _patches(x, k, strides, pad)
    lead = p.shape[:3]
    p = p.reshape(-1, k * k * c)
    y = jnp.dot(p, w.reshape(k * k * c, -1), preferred_element_type=jnp.float32)
    return y.reshape(lead + (-1,)).astype(x.dtype), p


def _im2col_conv(x: jax.Array, w: jax.Array, strides: int, pad: int) -> jax.Array:
    """The convolution as one matrix product over explicit patches."""
    return _patch_product(x, w, strides, pad)[0]


@jax.custom_vjp
def _im2col_same(x: jax.Array, w: jax.Array) -> jax.Array:
    """Stride-1 'same' convolution by patches, with a backward pass that is two more
    patch products (the input gradient is the same convolution of the output gradient
    with the flipped, transposed kernel) instead of scattering patch gradients."""
    return _im2col_conv(x, w, 1, w.shape[0] // 2)


def _im2col_same_fwd(x, w):
    y, p = _patch_product(x, w, 1, w.shape[0] // 2)
    return y, (p, w)


def _im2col_same_bwd(res, g):
    p, w = res
    k = w.shape[0]
    dw = jnp.dot(p.T, g.reshape(-1, g.shape[-1]), preferred_element_type=jnp.float32).reshape(w.shape)
    w_flip = jnp.swapaxes(w[::-1, ::-1], 2, 3)
    dx = _im2col_conv(g, w_flip, 1, k // 2)
    return dx, dw.astype(w.dtype)


_im2col_same.defvjp(_im2col_same_fwd, _im2col_same_bwd)


def conv2d(x: jax.Array, w: jax.Array, strides: int = 1, impl: str = "auto") -> jax.Array:
    """Square convolution, `x [B, H, W, C]`, `w [k, k, C, C']` (HWIO), zero padding `k // 2`.

    `impl`: "lax" (`lax.conv_general_dilated`), "dot" (explicit patches and one matrix
    product) or "auto", chosen per static shape: "dot" for 1x1 kernels and outputs of
    up to 2 x 2 pixels, "lax" otherwise. On XLA:CPU the library convolution is
    pathologically slow for very small images (a 3x3 conv on 2x2 x 512 takes ~0.5 s
    at batch 64, the product 5 ms) and slower than a plain matrix product for 1x1
    convolutions, forward and backward; see experiments/benchmarks/bench_models.py.
    Both give the same result up to float rounding.
    """
    k = w.shape[0]
    if impl == "auto":
        ho, wo = (x.shape[1] - 1) // strides + 1, (x.shape[2] - 1) // strides + 1
        impl = "dot" if k == 1 or ho * wo <= 4 else "lax"
    if impl == "dot":
        if strides == 1 and k % 2:
            return _im2col_same(x, w)
        return _im2col_conv(x, w, strides, k // 2)
    if impl != "lax":
        raise ValueError(f"conv2d: impl must be 'auto', 'lax' or 'dot', got {impl!r}")
    p = k // 2
    return jax.lax.conv_general_dilated(x, w, (strides, strides), ((p, p), (p, p)), dimension_numbers=_DN,
                                        preferred_element_type=jnp.float32 if x.dtype == jnp.float32 else None)


def max_pool3x3s2(x: jax.Array) -> jax.Array:
    """3x3 max pooling, stride 2, padding 1 (ResNet's stem), as the maximum of 9 strided
    slices: same values as `nn.max_pool`, and its gradient is elementwise (XLA:CPU's
    select-and-scatter for the pooling gradient is ~4x slower)."""
    b, h, w, c = x.shape
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    out = None
    for i in range(3):
        for j in range(3):
            s = jax.lax.slice(xp, (0, i, j, 0), (b, i + 2 * (ho - 1) + 1, j + 2 * (wo - 1) + 1, c), (1, 2, 2, 1))
            out = s if out is None else jnp.maximum(out, s)
    return out


class Conv(nn.Module):
    """A square 2D convolution with PyTorch padding (`kernel // 2`); parameters `kernel`
    `[k, k, Cin, features]` and `bias`, as `nn.Conv` names them."""

    features: int
    kernel: int = 3
    strides: int = 1
    use_bias: bool = False
    impl: str = "auto"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        w = self.param("kernel", nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
                       (self.kernel, self.kernel, x.shape[-1], self.features), jnp.float32)
        x = x.astype(self.dtype)
        y = conv2d(x, w.astype(self.dtype), self.strides, self.impl)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(self.dtype)
        return y


def conv(features: int, kernel: int = 3, strides: int = 1, use_bias: bool = False, dtype: Dtype = jnp.float32,
         name: str | None = None) -> Conv:
    return Conv(features, kernel, strides, use_bias=use_bias, dtype=dtype, name=name)


def _row_sum(x2d: jax.Array) -> jax.Array:
    """Float32 sum over the rows of `[M, C]` as a matrix-vector product: in a whole
    network step this is faster on XLA:CPU than a reduction (measured: ResNet-18 train
    step 395 ms vs 418-423 ms with one- or two-level reductions)."""
    ones = jnp.ones((x2d.shape[0],), x2d.dtype)
    return jnp.dot(ones, x2d, preferred_element_type=jnp.float32)


def _channel_sums(x2d: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sums of `x` and `x^2` over the rows of `[M, C]`."""
    return _row_sum(x2d), _row_sum(x2d * x2d)


@jax.custom_vjp
def _bn_train(x2d: jax.Array, scale: jax.Array, bias: jax.Array, eps: float):
    """Training-mode batch norm of `[M, C]`: returns (y, mean, biased var)."""
    return _bn_train_fwd(x2d, scale, bias, eps)[0]


def _bn_train_fwd(x2d, scale, bias, eps):
    n = x2d.shape[0]
    s1, s2 = _channel_sums(x2d)
    mean = s1 / n
    var = jnp.maximum(s2 / n - mean * mean, 0.0)
    inv = jax.lax.rsqrt(var + eps)
    mul = scale * inv
    y = x2d * mul.astype(x2d.dtype) + (bias - mean * mul).astype(x2d.dtype)
    return (y, mean, var), (x2d, mean, inv, scale)


def _bn_train_bwd(res, cts):
    # the statistics only feed the running averages (under stop_gradient): their
    # cotangents are zero, and only y's is used
    x2d, mean, inv, scale = res
    g = cts[0]
    n = x2d.shape[0]
    dbias = _row_sum(g)
    gx = _row_sum(g * x2d)
    dscale_raw = gx - mean * dbias  # sum(g * (x - mean))
    dscale = dscale_raw * inv
    # dx = scale * inv / n * (n g - dbias - xhat * dscale), xhat = (x - mean) inv
    a = (scale * inv).astype(g.dtype)
    k = (inv * dscale / n).astype(g.dtype)
    c = (dbias / n - mean * inv * dscale / n).astype(g.dtype)
    dx = a * (g - c - x2d * k)
    return dx.astype(x2d.dtype), dscale, dbias, None


_bn_train.defvjp(_bn_train_fwd, _bn_train_bwd)


class BatchNorm(nn.Module):
    """Batch norm over all axes but the last, PyTorch semantics (epsilon 1e-5, running
    averages with momentum 0.9 here = 0.1 in PyTorch, unbiased running variance).
    Variables as `nn.BatchNorm` names them: params `scale`, `bias`; batch_stats
    `mean`, `var`. Statistics are computed in float32 whatever `dtype`."""

    use_running_average: bool = True
    momentum: float = 0.9
    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32
    zero_init: bool = False
    affine: bool = True  # False: no scale/bias parameters (SimSiam's last projector layer)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        if self.affine:
            scale = self.param("scale", nn.initializers.zeros if self.zero_init else nn.initializers.ones, (c,),
                               jnp.float32)
            bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        else:
            scale, bias = jnp.ones((c,), jnp.float32), jnp.zeros((c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if self.use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            x2d = x.reshape(-1, c)
            n = x2d.shape[0]
            y, mean, var = _bn_train(x2d, scale, bias, self.epsilon)
            if not self.is_initializing():
                m = self.momentum
                ra_mean.value = m * ra_mean.value + (1 - m) * jax.lax.stop_gradient(mean)
                unbiased = var * (n / max(n - 1, 1))
                ra_var.value = m * ra_var.value + (1 - m) * jax.lax.stop_gradient(unbiased)
            return y.reshape(x.shape).astype(self.dtype)
        mul = scale * jax.lax.rsqrt(var + self.epsilon)
        add = bias - mean * mul
        return (x * mul.astype(self.dtype) + add.astype(self.dtype)).astype(self.dtype)


def batch_norm(train: bool, dtype: Dtype = jnp.float32, name: str | None = None, zero_init: bool = False):
    return BatchNorm(use_running_average=not train, dtype=dtype, zero_init=zero_init, name=name)


class ConvBN(nn.Module):
    """conv (no bias) -> batch norm -> optional ReLU."""

    features: int
    kernel: int = 3
    strides: int = 1
    relu: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = conv(self.features, self.kernel, self.strides, dtype=self.dtype, name="conv")(x)
        x = batch_norm(train, self.dtype, name="bn")(x)
        return nn.relu(x) if self.relu else x


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34, HRNet branches). Output channels = `features`."""

    features: int
    strides: int = 1
    dtype: Dtype = jnp.float32
    expansion = 1

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        residual = x
        y = conv(self.features, 3, self.strides, dtype=self.dtype, name="conv1")(x)
        y = nn.relu(batch_norm(train, self.dtype, name="bn1")(y))
        y = conv(self.features, 3, dtype=self.dtype, name="conv2")(y)
        y = batch_norm(train, self.dtype, name="bn2")(y)
        if self.strides != 1 or x.shape[-1] != self.features:
            residual = ConvBN(self.features, 1, self.strides, relu=False, dtype=self.dtype, name="downsample")(x, train)
        return nn.relu(y + residual)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided, torchvision v1.5) -> 1x1 x4 with a residual. Output channels = 4 * `features`."""

    features: int
    strides: int = 1
    dtype: Dtype = jnp.float32
    expansion = 4

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        out = self.features * 4
        residual = x
        y = conv(self.features, 1, dtype=self.dtype, name="conv1")(x)
        y = nn.relu(batch_norm(train, self.dtype, name="bn1")(y))
        y = conv(self.features, 3, self.strides, dtype=self.dtype, name="conv2")(y)
        y = nn.relu(batch_norm(train, self.dtype, name="bn2")(y))
        y = conv(out, 1, dtype=self.dtype, name="conv3")(y)
        y = batch_norm(train, self.dtype, name="bn3")(y)
        if self.strides != 1 or x.shape[-1] != out:
            residual = ConvBN(out, 1, self.strides, relu=False, dtype=self.dtype, name="downsample")(x, train)
        return nn.relu(y + residual)
