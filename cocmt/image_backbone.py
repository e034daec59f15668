"""Image backbone of the camera detector (CMT-C): images (N, 3, H, W) -> D-channel tokens at stride 8.

Trained from scratch (no pretrained weights are available here), so thin: a stride-2
stem, then three stages, each a stride-2 3x3 conv followed by ``layers[i]`` 3x3 convs,
at strides 4, 8 and 16. The stride-16 stage is brought to stride 8 and added to the
stride-8 stage's (an FPN's top-down step, 1x1 laterals to D), and one 3x3 conv smooths
the sum. Stride 8 keeps a car at 40 m (about 12 pixels wide at 256 pixels over 90
degrees) on more than one token.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from cocmt.backbone import conv_bn_relu

STRIDE = 8


class ImageBackbone(nn.Module):
    """(N, 3, H, W) -> (N, D, H/8, W/8), H and W multiples of 16."""

    def __init__(self, *, channels: tuple[int, int, int, int] = (32, 64, 128, 128),
                 layers: tuple[int, int, int] = (1, 2, 2), out_channels: int = 256):
        super().__init__()
        stem, *stages = channels
        self.stem = nn.Sequential(*conv_bn_relu(3, stem, stride=2), *conv_bn_relu(stem, stem))
        self.stages = nn.ModuleList()
        cin = stem
        for n, c in zip(layers, stages):
            mods = conv_bn_relu(cin, c, stride=2)
            for _ in range(n):
                mods += conv_bn_relu(c, c)
            self.stages.append(nn.Sequential(*mods))
            cin = c
        self.lateral8 = nn.Conv2d(stages[1], out_channels, 1)
        self.lateral16 = nn.Conv2d(stages[2], out_channels, 1)
        self.smooth = nn.Sequential(*conv_bn_relu(out_channels, out_channels))
        self.out_channels = out_channels

    def forward(self, images: Tensor) -> Tensor:
        n, _, h, w = images.shape
        assert h % 16 == 0 and w % 16 == 0, images.shape
        x4 = self.stages[0](self.stem(images))           # (N, c1, H/4, W/4)
        x8 = self.stages[1](x4)                           # (N, c2, H/8, W/8)
        x16 = self.stages[2](x8)                          # (N, c3, H/16, W/16)
        top = F.interpolate(self.lateral16(x16), size=x8.shape[-2:], mode="nearest")
        out = self.smooth(self.lateral8(x8) + top)        # (N, D, H/8, W/8)
        assert out.shape == (n, self.out_channels, h // STRIDE, w // STRIDE), out.shape
        return out
