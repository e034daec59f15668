"""BEV backbone and neck: pseudo-image (B, C, H, W) -> 256-channel tokens at stride 4.

Three blocks, each a stride-2 3x3 conv followed by ``layers[i]`` 3x3 convs (the
OpenCOOD reading of "3/5/8 layers"), at strides 2/4/8. Each block's output is brought
back to stride 2 (transposed convs) with ``upsample_channels`` channels, the three are
concatenated, and a stride-2 3x3 conv gives D channels at stride 4.
"""

from __future__ import annotations

from torch import Tensor, nn
import torch


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True)]


class BEVBackbone(nn.Module):
    """(B, C_in, H, W) -> (B, D, H/4, W/4)."""

    def __init__(self, *, in_channels: int, layers: tuple[int, int, int] = (3, 5, 8),
                 channels: tuple[int, int, int] = (64, 128, 256), upsample_channels: int = 128,
                 out_channels: int = 256):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.ups = nn.ModuleList()
        cin = in_channels
        for i, (n, c) in enumerate(zip(layers, channels)):
            mods = conv_bn_relu(cin, c, stride=2)
            for _ in range(n):
                mods += conv_bn_relu(c, c)
            self.blocks.append(nn.Sequential(*mods))
            factor = 2 ** i  # block i is at stride 2^(i+1); bring it back to stride 2
            up = (nn.Conv2d(c, upsample_channels, 1, bias=False) if factor == 1 else
                  nn.ConvTranspose2d(c, upsample_channels, factor, stride=factor, bias=False))
            self.ups.append(nn.Sequential(up, nn.BatchNorm2d(upsample_channels, eps=1e-3, momentum=0.01),
                                          nn.ReLU(inplace=True)))
            cin = c
        self.neck = nn.Sequential(*conv_bn_relu(3 * upsample_channels, out_channels, stride=2))
        self.out_channels = out_channels

    def forward(self, bev: Tensor) -> Tensor:
        b, _, h, w = bev.shape
        assert h % 8 == 0 and w % 8 == 0, bev.shape
        outs = []
        x = bev
        for block, up in zip(self.blocks, self.ups):
            x = block(x)
            outs.append(up(x))  # (B, U, H/2, W/2)
        x = self.neck(torch.cat(outs, dim=1))  # (B, 3U, H/2, W/2) -> (B, D, H/4, W/4)
        assert x.shape == (b, self.out_channels, h // 4, w // 4), x.shape
        return x
