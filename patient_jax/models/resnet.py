"""ResNet trunks (torchvision layout, v1.5: stride on the 3x3 conv) and the
SimpleBaseline keypoint head (Xiao et al., ECCV 2018).

Letters: B batch, H/W input height/width, C channels, K joints.
`ResNet(x [B, H, W, Cin])` returns `(features [B, H/32, W/32, C], aux)`,
C = 512 (18/34) or 2048 (50); `aux["pooled"] [B, C]` is the global average,
`aux["stages"]` the four stage outputs. Without the classifier the parameter
counts equal torchvision's: ResNet-18 11,176,512, ResNet-50 23,508,032.

`PoseResNet(x)` returns `(heatmaps [B, H/4, W/4, K], aux)`: three 4x4
stride-2 transposed convs (256 channels, BN, ReLU) and a 1x1 conv to K.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from patient_jax.models.layers import BasicBlock, Bottleneck, ConvBN, batch_norm, conv, max_pool3x3s2

__all__ = ["ResNet", "ResNet18", "ResNet34", "ResNet50", "ResNetTiny", "PoseResNet"]


class ResNet(nn.Module):
    stage_sizes: Sequence[int] = (2, 2, 2, 2)
    block: str = "basic"  # "basic" or "bottleneck"
    width: int = 64
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, dict]:
        if x.ndim != 4:
            raise ValueError(f"ResNet: expected images [B, H, W, C], got shape {tuple(x.shape)}")
        if x.shape[1] % 32 or x.shape[2] % 32:
            raise ValueError(f"ResNet: image height and width must be multiples of 32, got {tuple(x.shape[1:3])}")
        block = {"basic": BasicBlock, "bottleneck": Bottleneck}[self.block]
        x = x.astype(self.dtype)
        x = ConvBN(self.width, 7, 2, dtype=self.dtype, name="stem")(x, train)
        x = max_pool3x3s2(x)
        stages = []
        for s, n in enumerate(self.stage_sizes):
            for b in range(n):
                strides = 2 if s > 0 and b == 0 else 1
                x = block(self.width * 2 ** s, strides, dtype=self.dtype, name=f"layer{s + 1}_block{b}")(x, train)
            stages.append(x)
        return x, {"pooled": jnp.mean(x, axis=(1, 2)), "stages": tuple(stages)}


ResNet18 = partial(ResNet, stage_sizes=(2, 2, 2, 2), block="basic")
ResNet34 = partial(ResNet, stage_sizes=(3, 4, 6, 3), block="basic")
ResNet50 = partial(ResNet, stage_sizes=(3, 4, 6, 3), block="bottleneck")
ResNetTiny = partial(ResNet, stage_sizes=(1, 1, 1, 1), block="basic", width=8)


class PoseResNet(nn.Module):
    """SimpleBaseline: a ResNet trunk, three deconvolutions and a 1x1 heatmap conv."""

    backbone: nn.Module | None = None  # default: ResNet50(dtype=dtype)
    num_joints: int = 14
    deconv_width: int = 256
    num_deconv: int = 3
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, dict]:
        backbone = self.backbone if self.backbone is not None else ResNet50(dtype=self.dtype, name="backbone")
        feats, aux = backbone(x, train)
        y = feats
        for i in range(self.num_deconv):
            y = nn.ConvTranspose(self.deconv_width, (4, 4), strides=(2, 2), padding="SAME", use_bias=False,
                                 dtype=self.dtype, param_dtype=jnp.float32, name=f"deconv{i}")(y)
            y = nn.relu(batch_norm(train, self.dtype, name=f"deconv{i}_bn")(y))
        heatmaps = conv(self.num_joints, 1, use_bias=True, dtype=self.dtype, name="head")(y)
        return heatmaps, {**aux, "features": y}
