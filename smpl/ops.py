"""XLA helpers shared by the body model and the scene renderer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["materialise"]


@jax.custom_vjp
def materialise(x: ArrayLike) -> jax.Array:
    """`x` (any float, integer or bool dtype), written out to memory once: the output of an integer reduction (a bitwise or with
    zero; every bit kept), which XLA's CPU backend neither fuses into its consumers nor hands to
    YNNPACK. A consumer that reads `x` many times (a loop over joints, the taps of a blur) then
    reads memory instead of recomputing `x`'s producers each time (the renderer's blur: a frame
    2.1x faster; the skinning loops: `smpl.forward` 1.25x).

    `jax.lax.optimization_barrier` does not survive XLA's CPU pipeline, and a float sum with
    zero goes to YNNPACK, which ran it 100x slower. Its cotangent passes through unchanged.
    """
    x = jnp.asarray(x)
    floating = jnp.issubdtype(x.dtype, jnp.inexact)
    xi = jax.lax.bitcast_convert_type(x, jnp.dtype(f"uint{8 * x.dtype.itemsize}")) if floating else x
    xi = jax.lax.reduce(jnp.stack([xi, jnp.zeros_like(xi)]), jnp.zeros((), xi.dtype), jax.lax.bitwise_or, (0,))
    return jax.lax.bitcast_convert_type(xi, x.dtype) if floating else xi


materialise.defvjp(lambda x: (materialise(x), None), lambda _, g: (g,))
