"""The four networks of a `PredictConfig`, their variables' shapes, and fresh parameters.

- `networks(config)`: `(rgb, depth, fusion, regressor)` Flax modules.
- `variable_shapes(config)`: their variables as `jax.ShapeDtypeStruct` trees (what a
  bundle is checked against).
- `init_params(key, config)`: untrained `PredictParams` (benchmarks and tests).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from patient_jax import models as M
from patient_jax.data.inputs import depth_channels
from patient_jax.infer.types import PredictConfig, PredictParams

__all__ = ["networks", "variable_shapes", "init_params", "SHAPE_FIELDS"]


def networks(cfg: PredictConfig):
    """`(rgb, depth, fusion, regressor)`: the Flax modules of `cfg`."""
    rgb = M.hrnet(cfg.rgb_arch, num_joints=14, head=cfg.head)
    depth = M.hrnet(cfg.depth_arch, num_joints=14, head=cfg.head)
    fusion = M.AttentiveFusion(dim=cfg.fusion_dim, heads=cfg.fusion_heads, grid=cfg.fusion_grid,
                               hidden=cfg.fusion_hidden)
    return rgb, depth, fusion, M.regressor(cfg.regressor_arch)


def _fill(shapes, seed: int):
    """Values for a tree of shapes: BatchNorm scales and variances 1, biases and means 0,
    other weights N(0, 1 / fan_in) (LeCun normal)."""
    rng = np.random.default_rng(seed)

    def one(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        if name in ("scale", "var"):
            return jnp.ones(leaf.shape, leaf.dtype)
        if name in ("bias", "mean") or len(leaf.shape) < 2:
            return jnp.zeros(leaf.shape, leaf.dtype)
        fan_in = int(np.prod(leaf.shape[:-1]))
        return jnp.asarray(rng.normal(0, 1 / np.sqrt(fan_in), leaf.shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(one, shapes)


# the PredictConfig fields that shape the networks' variables (the rest are settings and data)
SHAPE_FIELDS = ("input_size", "rgb_arch", "depth_arch", "depth_input", "head", "fusion_dim", "fusion_heads",
                "fusion_grid", "fusion_hidden", "regressor_arch", "regressor_heatmap_size")


def variable_shapes(config: PredictConfig, dtype=jnp.float32):
    """The four networks' variables as shapes (`jax.ShapeDtypeStruct` trees). Traced once per
    `SHAPE_FIELDS` and dtype in a process (a bundle and its re-bundled copies share it)."""
    shapes = _variable_shapes(tuple(getattr(config, f) for f in SHAPE_FIELDS), jnp.dtype(dtype).name)
    return jax.tree.map(lambda s: s, shapes)  # a fresh tree: the cached one stays as it was


@functools.lru_cache(maxsize=8)
def _variable_shapes(fields: tuple, dtype: str):
    config = PredictConfig(**dict(zip(SHAPE_FIELDS, fields)))
    rgb, depth, fusion, reg = networks(config)
    S, h = config.input_size, config.regressor_heatmap_size
    key = jax.random.PRNGKey(0)
    rgb_x, dep_x = jnp.zeros((1, S, S, 3), dtype), jnp.zeros((1, S, S, depth_channels(config.depth_input)), dtype)
    s_rgb = jax.eval_shape(rgb.init, key, rgb_x)
    s_dep = jax.eval_shape(depth.init, key, dep_x)
    hm, aux = jax.eval_shape(rgb.apply, s_rgb, rgb_x)
    f = jax.ShapeDtypeStruct(aux["features"].shape, dtype)
    s_fus = jax.eval_shape(fusion.init, key, f, f, hm, hm)
    s_reg = jax.eval_shape(reg.init, key, jnp.zeros((1, h, h, 14), dtype))
    return s_rgb, s_dep, s_fus, s_reg


def init_params(key: jax.Array, config: PredictConfig = PredictConfig(), body: smpl.BodyModel | None = None,
                dtype=jnp.float32) -> PredictParams:
    """Freshly initialised `PredictParams` of `config` (for benchmarks and tests; untrained)."""
    body = smpl.load(config.body_model) if body is None else body
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    v_rgb, v_dep, v_fus, v_reg = (_fill(t, seed + i) for i, t in enumerate(variable_shapes(config, dtype)))
    return PredictParams(rgb=v_rgb, depth=v_dep, fusion=v_fus, regressor=v_reg, body=body, config=config)
