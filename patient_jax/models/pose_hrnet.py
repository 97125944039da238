"""HRNet for 2D pose (Sun et al., CVPR 2019), "pose_hrnet" layout.

Letters: B batch, H/W input height/width (multiples of 32), C channels,
K joints. Input `[B, H, W, Cin]` (Cin = 3 for RGB, 1 for depth), output
heatmaps `[B, H/4, W/4, K]`.

Layout (REFERENCE.md, "Reference architectures"): a stem of two 3x3 stride-2
convs to 64 channels; stage 1 = 4 bottlenecks (256 channels); stages 2/3/4
with 1/4/3 modules of 2/3/4 parallel branches (4 basic blocks each, widths
w, 2w, 4w, 8w) exchanging information by summation (upsampling: 1x1 conv +
BN + nearest; downsampling: strided 3x3 convs); the last module of stage 4
fuses into the highest-resolution branch only, and a 1x1 conv maps its w
channels to K heatmaps. HRNet-W32 with 17 joints has 28.5 M parameters.

`aux` holds:
- "features" `[B, H/4, W/4, w]`: the fused last-stage features the heatmap
  head reads (what the attentive fusion takes);
- "branches": the last stage's per-branch outputs (before its final fusion),
  `[B, H/4, W/4, w]`, `[B, H/8, W/8, 2w]`, `[B, H/16, W/16, 4w]`, `[B, H/32, W/32, 8w]`;
- "pooled" `[B, 15w]`: the global average of every branch, concatenated
  (what SimSiam's projector reads);
- "logits" `[B, H/4, W/4, K]` (`head="softmax"` only): the spatial logits.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from patient_jax.models.layers import BasicBlock, Bottleneck, ConvBN, conv

__all__ = ["HRNet", "HRNetW18", "HRNetW32", "HRNetW48", "HRNetTiny"]


def _upsample(x: jax.Array, factor: int) -> jax.Array:
    """Nearest-neighbour upsampling of `[B, h, w, C]` by an integer factor."""
    b, h, w, c = x.shape
    x = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, factor, w, factor, c))
    return x.reshape(b, h * factor, w * factor, c)


class HRModule(nn.Module):
    """Parallel branches of basic blocks, then the multi-resolution fusion."""

    widths: Sequence[int]
    num_blocks: int = 4
    multi_scale_output: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, xs: list, train: bool = False) -> tuple[list, list]:
        n = len(self.widths)
        ys = []
        for i, x in enumerate(xs):
            for b in range(self.num_blocks):
                x = BasicBlock(self.widths[i], dtype=self.dtype, name=f"branch{i}_block{b}")(x, train)
            ys.append(x)
        if n == 1:
            return ys, ys
        out = []
        for i in range(n if self.multi_scale_output else 1):
            acc = None
            for j in range(n):
                if j == i:
                    y = ys[j]
                elif j > i:  # lower resolution: 1x1 conv + BN, nearest upsampling
                    y = ConvBN(self.widths[i], 1, relu=False, dtype=self.dtype, name=f"fuse{i}_{j}")(ys[j], train)
                    y = _upsample(y, 2 ** (j - i))
                else:  # higher resolution: i - j strided 3x3 convs
                    y = ys[j]
                    for k in range(i - j):
                        last = k == i - j - 1
                        y = ConvBN(self.widths[i] if last else self.widths[j], 3, 2, relu=not last,
                                   dtype=self.dtype, name=f"fuse{i}_{j}_{k}")(y, train)
                acc = y if acc is None else acc + y
            out.append(nn.relu(acc))
        return out, ys


class HRNet(nn.Module):
    """HRNet pose network; `num_joints=0` builds the backbone without the heatmap head."""

    width: int = 32
    num_joints: int = 14  # SLP / LSP keypoints (17 for COCO)
    stage_modules: Sequence[int] = (1, 4, 3)  # modules in stages 2, 3, 4
    num_blocks: int = 4  # basic blocks per branch (stages 2-4)
    stage1_blocks: int = 4
    stem_width: int = 64
    # "linear": the head's output is the heatmap (trained by MSE, HRNet's recipe);
    # "softmax": the head gives per-joint spatial logits (trained by cross-entropy against the
    # normalised Gaussian), and the heatmap is `exp(logits - max)`: peak 1, Gaussian where the
    # logits are quadratic, so the consumers of heatmaps (decoding, fusion) take it unchanged
    head: str = "linear"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, dict]:
        if x.ndim != 4:
            raise ValueError(f"HRNet: expected images [B, H, W, C], got shape {tuple(x.shape)}")
        if x.shape[1] % 32 or x.shape[2] % 32:
            raise ValueError(f"HRNet: image height and width must be multiples of 32, got {tuple(x.shape[1:3])}")
        x = x.astype(self.dtype)
        x = ConvBN(self.stem_width, 3, 2, dtype=self.dtype, name="stem1")(x, train)
        x = ConvBN(self.stem_width, 3, 2, dtype=self.dtype, name="stem2")(x, train)
        for b in range(self.stage1_blocks):
            x = Bottleneck(64, dtype=self.dtype, name=f"layer1_block{b}")(x, train)
        xs = [x]
        ys = xs
        for s, modules in enumerate(self.stage_modules):
            stage = s + 2
            widths = [self.width * 2 ** i for i in range(stage)]
            # transition: keep (or re-width) existing branches, add a strided branch from the lowest
            new = []
            for i, w in enumerate(widths):
                if i < len(xs):
                    y = xs[i]
                    if y.shape[-1] != w:
                        y = ConvBN(w, 3, dtype=self.dtype, name=f"transition{stage - 1}_{i}")(y, train)
                else:
                    y = ConvBN(w, 3, 2, dtype=self.dtype, name=f"transition{stage - 1}_{i}")(xs[-1], train)
                new.append(y)
            xs = new
            for m in range(modules):
                last = stage == 1 + len(self.stage_modules) and m == modules - 1
                xs, ys = HRModule(widths, self.num_blocks, multi_scale_output=not last, dtype=self.dtype,
                                  name=f"stage{stage}_module{m}")(xs, train)
        feats = xs[0]
        pooled = jnp.concatenate([jnp.mean(y, axis=(1, 2)) for y in ys], axis=-1)
        aux = {"features": feats, "branches": tuple(ys), "pooled": pooled}
        if not self.num_joints:
            return feats, aux
        if self.head not in ("linear", "softmax"):
            raise ValueError(f"HRNet: head must be 'linear' or 'softmax', got {self.head!r}")
        heatmaps = conv(self.num_joints, 1, use_bias=True, dtype=self.dtype, name="head")(feats)
        if self.head == "softmax":
            aux["logits"] = heatmaps
            heatmaps = jnp.exp(heatmaps - jnp.max(heatmaps, axis=(1, 2), keepdims=True))
        return heatmaps, aux


HRNetW18 = partial(HRNet, width=18)
HRNetW32 = partial(HRNet, width=32)
HRNetW48 = partial(HRNet, width=48)
# HRNet-W18-Small-v2's layout: fewer modules and blocks (a CPU-sized detector)
HRNetW18Small = partial(HRNet, width=18, stage_modules=(1, 3, 2), num_blocks=2, stage1_blocks=2)
# for tests: 3 stages of one module, one block per branch, narrow
HRNetTiny = partial(HRNet, width=8, stage_modules=(1, 1, 1), num_blocks=1, stage1_blocks=1, stem_width=16)
# for fast-compiling tests: two branches only
HRNetMicro = partial(HRNet, width=8, stage_modules=(1,), num_blocks=1, stage1_blocks=1, stem_width=16)

HRNET_ARCHS = {"micro": HRNetMicro, "tiny": HRNetTiny, "w18_small": HRNetW18Small, "w18": HRNetW18,
               "w32": HRNetW32, "w48": HRNetW48}


def hrnet(arch: str, **kw) -> HRNet:
    """An HRNet by name: one of `HRNET_ARCHS` ("micro", "tiny", "w18_small", "w18", "w32", "w48")."""
    if arch not in HRNET_ARCHS:
        raise ValueError(f"unknown HRNet arch {arch!r}; choose one of {sorted(HRNET_ARCHS)}")
    return HRNET_ARCHS[arch](**kw)
