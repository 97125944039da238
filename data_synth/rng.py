"""Many random draws from one `jax.random` call.

On the CPU, XLA compiles each `jax.random` call (a threefry hash) into its own kernel,
about half a second of compile per call on this 2-core machine; a pair sampler with ~30
draws spent most of its 13 s compile there. `Draws(key, n)` makes `n` uniforms in one call
and hands them out in order, turned into the distributions the samplers need. The same key
gives the same draws; each draw is independent of the others (distinct uniforms).

    d = Draws(key, 64)
    height = d.uniform((), 1.9, 2.3)
    cat = d.choice(jnp.array([0.6, 0.2, 0.2]))
    noise = d.normal((14, 2))
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Draws"]


class Draws:
    """`n` uniforms in [0, 1) from `key`, taken in order (trace-time bookkeeping only)."""

    def __init__(self, key: jax.Array, n: int, dtype=jnp.float32):
        self._u = jax.random.uniform(key, (int(n),), dtype)
        self._n, self._i, self.dtype = int(n), 0, dtype

    @property
    def used(self) -> int:
        return self._i

    def take(self, shape=()) -> jax.Array:
        """Uniforms in [0, 1) of `shape`."""
        shape = tuple(shape) if isinstance(shape, (tuple, list)) else (int(shape),)
        k = math.prod(shape)
        assert self._i + k <= self._n, f"Draws: {self._i + k} uniforms needed, {self._n} drawn"
        out = self._u[self._i:self._i + k].reshape(shape)
        self._i += k
        return out

    def uniform(self, shape=(), minval=0.0, maxval=1.0) -> jax.Array:
        """As `jax.random.uniform(key, shape, minval=, maxval=)`."""
        lo, hi = jnp.asarray(minval, self.dtype), jnp.asarray(maxval, self.dtype)
        return lo + self.take(shape) * (hi - lo)

    def bernoulli(self, p, shape=()) -> jax.Array:
        """True with probability `p`."""
        return self.take(shape) < p

    def randint(self, shape, minval: int, maxval) -> jax.Array:
        """Integers in [minval, maxval), uniform (`maxval` may be traced)."""
        span = jnp.asarray(maxval) - minval
        i = jnp.floor(self.take(shape) * span).astype(jnp.int32)
        return minval + jnp.clip(i, 0, span - 1)

    def choice(self, p, shape=()) -> jax.Array:
        """Category indices drawn with probabilities `p [C]` (normalised here)."""
        c = jnp.cumsum(jnp.asarray(p, self.dtype))
        u = self.take(shape) * c[-1]
        return jnp.clip(jnp.sum(u[..., None] >= c, axis=-1), 0, c.shape[0] - 1).astype(jnp.int32)

    def normal(self, shape=(), dtype=None) -> jax.Array:
        """Standard normals (inverse CDF of the uniforms, kept inside the open interval)."""
        dtype = dtype or self.dtype
        eps = np.finfo(np.dtype(self.dtype)).eps
        v = jnp.clip(2.0 * self.take(shape) - 1.0, -1.0 + eps, 1.0 - eps)
        return (np.sqrt(2.0) * jax.scipy.special.erfinv(v)).astype(dtype)
