"""Attentive RGB-D fusion (the paper's Fig. 2) and the two-branch keypoint network.

Letters: B batch, h/w feature height/width (1/4 of the input), C feature
channels, K joints, g token grid side, N = g * g tokens per modality,
D token width, A attention heads.

`AttentiveFusion(feat_rgb, feat_depth, hm_rgb, hm_depth)`:
1. each modality's last-stage features `[B, h, w, C]` -> 1x1 conv to D,
   average-pooled to a g x g grid -> N tokens, plus a learned position
   embedding per modality;
2. intra-modal attention: a pre-norm self-attention block (attention + MLP)
   per modality over its own tokens;
3. inter-modal attention: the RGB tokens attend to the depth tokens and the
   depth tokens to the RGB tokens (pre-norm cross-attention + MLP);
4. the mean token of each modality, concatenated, goes through a 2-layer
   classifier to a logit; `score = sigmoid(logit)` in (0, 1) is
   P(RGB branch is the more reliable);
5. fused heatmaps `score * hm_rgb + (1 - score) * hm_depth`.

Returns `(fused [B, h, w, K], aux)`, aux: "score" [B], "logit" [B] and
"attention": {"rgb_self", "depth_self" [B, A, N, N], "rgb_to_depth",
"depth_to_rgb" [B, A, N, N] (query modality first)}.
By default the features are under `stop_gradient` (the paper trains the
classifier on top of trained detectors); `score=` overrides the classifier
(e.g. 1.0 = RGB only, 0.5 = plain average).

Training label (`fusion_labels`): 1 where the RGB branch's mean keypoint
error over visible joints is lower than the depth branch's, else 0; loss
`fusion_loss`: binary cross-entropy on the logit.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.typing import ArrayLike

from patient_jax.models.layers import conv

__all__ = ["Attention", "AttentiveFusion", "AttentiveFusionTiny", "RGBDKeypointNet", "fusion_labels", "fusion_loss"]


class Attention(nn.Module):
    """Multi-head dot-product attention returning its weights: `(q_in [B, Nq, D], kv_in [B, Nk, D])`
    -> `(out [B, Nq, D], weights [B, A, Nq, Nk])`."""

    dim: int
    heads: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, q_in: jax.Array, kv_in: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.dim % self.heads:
            raise ValueError(f"Attention: dim {self.dim} must be a multiple of heads {self.heads}")
        dh = self.dim // self.heads
        dense = lambda n: nn.Dense(self.dim, dtype=self.dtype, param_dtype=jnp.float32, name=n)  # noqa: E731
        split = lambda x: x.reshape(x.shape[:-1] + (self.heads, dh))  # noqa: E731
        q, k, v = split(dense("query")(q_in)), split(dense("key")(kv_in)), split(dense("value")(kv_in))
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / jnp.sqrt(dh)
        w = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", w.astype(self.dtype), v).reshape(q_in.shape[:-1] + (self.dim,))
        return dense("out")(out), w


class _Block(nn.Module):
    """Pre-norm (cross-)attention + MLP, residual."""

    dim: int
    heads: int
    mlp_ratio: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        ln = lambda n: nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32, name=n)  # noqa: E731
        q = ln("ln_q")(x)
        kv = q if context is None else ln("ln_kv")(context)
        a, w = Attention(self.dim, self.heads, self.dtype, name="attention")(q, kv)
        x = x + a
        h = nn.Dense(self.dim * self.mlp_ratio, dtype=self.dtype, param_dtype=jnp.float32, name="mlp1")(ln("ln_mlp")(x))
        x = x + nn.Dense(self.dim, dtype=self.dtype, param_dtype=jnp.float32, name="mlp2")(nn.gelu(h))
        return x, w


class AttentiveFusion(nn.Module):
    dim: int = 128
    heads: int = 4
    grid: int = 8
    mlp_ratio: int = 2
    hidden: int = 128
    stop_gradient: bool = True
    dtype: Any = jnp.float32

    def _tokens(self, f: jax.Array, name: str) -> jax.Array:
        B, h, w, _ = f.shape
        g = self.grid
        if h % g or w % g:
            raise ValueError(f"AttentiveFusion: feature size {(h, w)} must be a multiple of grid {g}")
        t = conv(self.dim, 1, use_bias=True, dtype=self.dtype, name=f"{name}_embed")(f)
        t = t.reshape(B, g, h // g, g, w // g, self.dim).mean(axis=(2, 4)).reshape(B, g * g, self.dim)
        pos = self.param(f"{name}_pos", nn.initializers.normal(0.02), (g * g, self.dim), jnp.float32)
        return t + pos.astype(t.dtype)

    @nn.compact
    def __call__(self, feat_rgb: jax.Array, feat_depth: jax.Array, hm_rgb: jax.Array, hm_depth: jax.Array,
                 score: ArrayLike | None = None) -> tuple[jax.Array, dict]:
        if feat_rgb.ndim != 4 or feat_depth.ndim != 4 or feat_rgb.shape[:3] != feat_depth.shape[:3]:
            raise ValueError(f"AttentiveFusion: expected features [B, h, w, C] of one size, got "
                             f"{tuple(feat_rgb.shape)} and {tuple(feat_depth.shape)}")
        if hm_rgb.shape != hm_depth.shape or hm_rgb.ndim != 4 or hm_rgb.shape[0] != feat_rgb.shape[0]:
            raise ValueError(f"AttentiveFusion: expected heatmaps [B, h, w, K] of one shape, got "
                             f"{tuple(hm_rgb.shape)} and {tuple(hm_depth.shape)}")
        if self.stop_gradient:
            feat_rgb, feat_depth = jax.lax.stop_gradient(feat_rgb), jax.lax.stop_gradient(feat_depth)
        r = self._tokens(feat_rgb.astype(self.dtype), "rgb")
        d = self._tokens(feat_depth.astype(self.dtype), "depth")
        blk = lambda n: _Block(self.dim, self.heads, self.mlp_ratio, self.dtype, name=n)  # noqa: E731
        r, w_rr = blk("rgb_self")(r)
        d, w_dd = blk("depth_self")(d)
        r2, w_rd = blk("rgb_cross")(r, d)
        d2, w_dr = blk("depth_cross")(d, r)
        pooled = jnp.concatenate([r2.mean(1), d2.mean(1)], -1)
        pooled = nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32, name="ln_out")(pooled)
        h = nn.relu(nn.Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32, name="cls1")(pooled))
        logit = nn.Dense(1, dtype=self.dtype, param_dtype=jnp.float32, name="cls2")(h)[:, 0].astype(jnp.float32)
        s = jax.nn.sigmoid(logit)
        if score is not None:
            s = jnp.broadcast_to(jnp.asarray(score, jnp.float32), s.shape)
        sb = s[:, None, None, None].astype(hm_rgb.dtype)
        fused = sb * hm_rgb + (1 - sb) * hm_depth
        aux = {"score": s, "logit": logit,
               "attention": {"rgb_self": w_rr, "depth_self": w_dd, "rgb_to_depth": w_rd, "depth_to_rgb": w_dr}}
        return fused, aux


def AttentiveFusionTiny(**kw) -> AttentiveFusion:
    """A small fusion head for tests."""
    return AttentiveFusion(**{"dim": 16, "heads": 2, "grid": 4, "hidden": 16, **kw})


class RGBDKeypointNet(nn.Module):
    """RGB and depth keypoint detectors with attentive fusion.

    `(rgb [B, H, W, 3], depth [B, H, W, 1]) -> (fused heatmaps [B, H/4, W/4, K], aux)`; aux:
    "rgb_heatmaps", "depth_heatmaps", "score", "logit", "attention", and each branch's aux
    ("rgb_aux", "depth_aux", with its "features"). Children "rgb", "depth", "fusion".
    """

    rgb: nn.Module
    depth: nn.Module
    fusion: nn.Module

    @nn.compact
    def __call__(self, rgb: jax.Array, depth: jax.Array, train: bool = False,
                 score: ArrayLike | None = None) -> tuple[jax.Array, dict]:
        if rgb.ndim != 4 or depth.ndim != 4 or rgb.shape[:3] != depth.shape[:3]:
            raise ValueError(f"RGBDKeypointNet: expected rgb [B, H, W, 3] and depth [B, H, W, 1] of one size, got "
                             f"{tuple(rgb.shape)} and {tuple(depth.shape)}")
        hr, ar = self.rgb(rgb, train)
        hd, ad = self.depth(depth, train)
        fused, fa = self.fusion(ar["features"], ad["features"], hr, hd, score=score)
        return fused, {"rgb_heatmaps": hr, "depth_heatmaps": hd, **fa, "rgb_aux": ar, "depth_aux": ad}


def fusion_labels(pred_rgb: ArrayLike, pred_depth: ArrayLike, target: ArrayLike, visible: ArrayLike) -> jax.Array:
    """`[B, K, 2]` keypoints of each branch, the targets and `visible [B, K]` -> labels `[B]`:
    1.0 where the RGB branch's mean error over visible joints is lower, else 0.0."""
    pr, pd, t, v = (jnp.asarray(a) for a in (pred_rgb, pred_depth, target, visible))
    if not (pr.shape == pd.shape == t.shape) or pr.shape[-1] != 2 or v.shape != pr.shape[:-1]:
        raise ValueError(f"fusion_labels: expected [B, K, 2] predictions and targets and visible [B, K], got "
                         f"{tuple(pr.shape)}, {tuple(pd.shape)}, {tuple(t.shape)}, {tuple(v.shape)}")
    v = v.astype(jnp.float32)
    n = jnp.maximum(v.sum(-1), 1.0)
    er = (jnp.linalg.norm(pr - t, axis=-1) * v).sum(-1) / n
    ed = (jnp.linalg.norm(pd - t, axis=-1) * v).sum(-1) / n
    return (er < ed).astype(jnp.float32)


def fusion_loss(logit: ArrayLike, labels: ArrayLike) -> jax.Array:
    """Mean binary cross-entropy of the classifier's `logit [B]` against `labels [B]`."""
    logit, labels = jnp.asarray(logit), jnp.asarray(labels)
    if logit.shape != labels.shape:
        raise ValueError(f"fusion_loss: logit {tuple(logit.shape)} and labels {tuple(labels.shape)} differ")
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logit, labels))
