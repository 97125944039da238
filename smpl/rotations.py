"""Rotation conversions, batched over any leading dims, safe to differentiate.

Shapes: `...` is any number of leading (batch) dims.
- axis-angle `[..., 3]`: direction = axis, norm = angle in radians.
- rotation matrix `[..., 3, 3]`, acting on column vectors (`R @ x`).
- quaternion `[..., 4]` as (w, x, y, z), scalar first.
- 6D `[..., 6]` (Zhou et al., CVPR 2019): the first two *columns* of the
  matrix, concatenated `(R[:, 0], R[:, 1])`.

Every function here is finite in value and gradient at the identity (zero
angle) and stable near an angle of pi.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "axis_angle_to_quaternion",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "skew",
]

# Below this squared angle the Taylor series is used (float32: angle < 1e-4).
_SMALL_SQ = 1e-8


def _check_last(x: jax.Array, dims: tuple[int, ...], what: str) -> None:
    if x.ndim < len(dims) or tuple(x.shape[x.ndim - len(dims):]) != dims:
        want = ", ".join(str(d) for d in dims)
        raise ValueError(f"{what}: expected an array of shape [..., {want}], got {tuple(x.shape)}")


def _as_float(x: ArrayLike) -> jax.Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _sinc(t: jax.Array, t2: jax.Array, small: jax.Array) -> jax.Array:
    """sin(t)/t with a Taylor branch at 0 whose gradient is also right."""
    t_safe = jnp.where(small, 1.0, t)
    return jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t_safe) / t_safe)


def skew(v: ArrayLike) -> jax.Array:
    """Cross-product matrix `[..., 3, 3]` of `v [..., 3]`: `skew(v) @ x == cross(v, x)`."""
    v = _as_float(v)
    _check_last(v, (3,), "skew")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(v.shape[:-1] + (3, 3))


def rodrigues(x: jax.Array, y: jax.Array, z: jax.Array) -> list[jax.Array]:
    """The 9 entries (row-major) of the rotation for axis-angle components x, y, z."""
    t2 = x * x + y * y + z * z
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = _sinc(t, t2, small)
    half = _sinc(0.5 * t, 0.25 * t2, small)
    b = 0.5 * half * half
    c = 1.0 - b * t2  # cos(t)
    return [
        c + b * x * x, b * x * y - a * z, b * x * z + a * y,
        b * x * y + a * z, c + b * y * y, b * y * z - a * x,
        b * x * z - a * y, b * y * z + a * x, c + b * z * z,
    ]


def axis_angle_to_matrix(aa: ArrayLike) -> jax.Array:
    """Rodrigues' formula. `[..., 3] -> [..., 3, 3]`.

    R = cos(t) I + sin(t)/t K + (1 - cos(t))/t^2 a a^T, with K = skew(a) and
    t = |a|; (1 - cos t)/t^2 is evaluated as sinc(t/2)^2 / 2 so that it keeps
    full precision for small angles.
    """
    aa = _as_float(aa)
    _check_last(aa, (3,), "axis_angle_to_matrix")
    r = rodrigues(aa[..., 0], aa[..., 1], aa[..., 2])
    return jnp.stack(r, axis=-1).reshape(aa.shape[:-1] + (3, 3))


def axis_angle_to_quaternion(aa: ArrayLike) -> jax.Array:
    """`[..., 3] -> [..., 4]` unit quaternion (w, x, y, z)."""
    aa = _as_float(aa)
    _check_last(aa, (3,), "axis_angle_to_quaternion")
    t2 = jnp.sum(aa * aa, axis=-1)
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    # sin(t/2)/t = 0.5 * sinc(t/2)
    s = 0.5 * _sinc(0.5 * t, 0.25 * t2, small)
    w = jnp.where(small, 1.0 - t2 / 8.0, jnp.cos(0.5 * t))
    return jnp.concatenate([w[..., None], aa * s[..., None]], axis=-1)


def quaternion_to_axis_angle(q: ArrayLike) -> jax.Array:
    """`[..., 4]` (w, x, y, z), any norm > 0 `-> [..., 3]` with angle in [0, pi]."""
    q = _as_float(q)
    _check_last(q, (4,), "quaternion_to_axis_angle")
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0: angle in [0, pi]
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _SMALL_SQ * jnp.maximum(w * w, 1e-30)
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    # angle / |v| with angle = 2 atan2(|v|, w); Taylor for small |v|/w.
    ratio = jnp.where(
        small,
        2.0 / w_safe - 2.0 * n2 / (3.0 * w_safe ** 3),
        2.0 * jnp.arctan2(n, w) / n,
    )
    return v * ratio[..., None]


def quaternion_to_matrix(q: ArrayLike) -> jax.Array:
    """`[..., 4]` (w, x, y, z) `-> [..., 3, 3]`; the quaternion is normalised first."""
    q = _as_float(q)
    _check_last(q, (4,), "quaternion_to_matrix")
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return jnp.stack(r, axis=-1).reshape(q.shape[:-1] + (3, 3))


def _safe_sqrt(x: jax.Array) -> jax.Array:
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def matrix_to_quaternion(m: ArrayLike) -> jax.Array:
    """`[..., 3, 3] -> [..., 4]` (w, x, y, z), w >= 0.

    Shepperd's method: of the four ways of recovering the quaternion, use the
    one whose pivot (|w|, |x|, |y| or |z|) is largest, so that nothing is
    divided by a small number anywhere, including near 180 degrees.
    """
    m = _as_float(m)
    _check_last(m, (3, 3), "matrix_to_quaternion")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * pivot^2 for each candidate
    t = jnp.stack([
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ], axis=-1)
    r = _safe_sqrt(t)  # 2 * |pivot|
    cands = jnp.stack([
        jnp.stack([r[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1),
        jnp.stack([m21 - m12, r[..., 1] ** 2, m10 + m01, m02 + m20], -1),
        jnp.stack([m02 - m20, m10 + m01, r[..., 2] ** 2, m12 + m21], -1),
        jnp.stack([m10 - m01, m20 + m02, m21 + m12, r[..., 3] ** 2], -1),
    ], axis=-2)  # [..., 4 candidates, 4]; candidate i = q * (4 q_i)
    best = jnp.argmax(t, axis=-1)
    denom = 2.0 * jnp.maximum(r, 0.1)  # 4 |q_i|; the chosen pivot has t >= 1
    cands = cands / denom[..., :, None]
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_to_axis_angle(m: ArrayLike) -> jax.Array:
    """`[..., 3, 3] -> [..., 3]`, stable near 0 and pi (through the quaternion)."""
    return quaternion_to_axis_angle(matrix_to_quaternion(m))


def rot6d_to_matrix(x: ArrayLike) -> jax.Array:
    """Gram-Schmidt of the two 3-vectors in `x [..., 6]` -> `[..., 3, 3]` (columns b1, b2, b3)."""
    x = _as_float(x)
    _check_last(x, (6,), "rot6d_to_matrix")
    a1, a2 = x[..., 0:3], x[..., 3:6]
    eps = jnp.finfo(x.dtype).tiny
    b1 = a1 / jnp.sqrt(jnp.sum(a1 * a1, -1, keepdims=True) + eps)
    u2 = a2 - jnp.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = u2 / jnp.sqrt(jnp.sum(u2 * u2, -1, keepdims=True) + eps)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(m: ArrayLike) -> jax.Array:
    """`[..., 3, 3] -> [..., 6]`: the first two columns."""
    m = _as_float(m)
    _check_last(m, (3, 3), "matrix_to_rot6d")
    return jnp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)
