"""The 2D3D-MATR image backbone: a ResNet-style encoder with an FPN decoder.

Widths derive from ``base_channels`` (b): encoder b, b, 2b, 4b at 1/2, 1/2, 1/4, 1/8; the decoder mirrors them.
Paper size is ``ImageBackbone(1, 128, 128)``; a reduced variant only changes ``base_channels`` / ``out_channels``.
"""

from __future__ import annotations

import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from fsi2p.models.layers import BasicBlock, ConvBlock, conv1x1


def _upsample(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear, ``align_corners=True`` (the baseline's choice everywhere)."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class ImageBackbone(nn.Module):
    """ResNet-ish FPN. forward: image (B, Cin, H, W) -> ``[full, half, quarter, eighth]``:

    - full:    (B, out_channels, H, W)         fine features (used for fine matching)
    - half:    (B, b, ceil(H/2), ceil(W/2))    decoder at 1/2
    - quarter: (B, 2b, ceil(H/4), ceil(W/4))   decoder at 1/4
    - eighth:  (B, 4b, ceil(H/8), ceil(W/8))   ``latent_s4`` (feeds the coarse tokens)

    Upsampling targets the skip feature's exact size, so any H, W works (the baseline does the same).
    """

    def __init__(self, in_channels: int = 1, base_channels: int = 128, out_channels: int = 128, dilation: int = 1):
        super().__init__()
        b1, b2, b4 = base_channels, base_channels * 2, base_channels * 4
        self.in_channels = in_channels
        self.base_channels = base_channels
        self.out_channels = out_channels
        self.encoder1 = ConvBlock(in_channels, b1, 7, stride=2, padding=3)
        self.encoder2 = nn.Sequential(BasicBlock(b1, b1, 1, dilation), BasicBlock(b1, b1, 1, dilation))
        self.encoder3 = nn.Sequential(BasicBlock(b1, b2, 2, dilation), BasicBlock(b2, b2, 1, dilation))
        self.encoder4 = nn.Sequential(BasicBlock(b2, b4, 2, dilation), BasicBlock(b4, b4, 1, dilation))

        self.decoder4_1 = conv1x1(b4, b4)
        self.decoder3_1 = conv1x1(b2, b4)
        self.decoder3_2 = nn.Sequential(ConvBlock(b4, b4, 3, padding=1), ConvBlock(b4, b2, 3, padding=1, norm=False,
                                                                                   act=False))
        self.decoder2_1 = conv1x1(b1, b2)
        self.decoder2_2 = nn.Sequential(ConvBlock(b2, b2, 3, padding=1), ConvBlock(b2, b1, 3, padding=1, norm=False,
                                                                                   act=False))
        self.decoder1_1 = conv1x1(b1, b1)
        self.decoder1_2 = nn.Sequential(ConvBlock(b1, b1, 3, padding=1), ConvBlock(b1, b1, 3, padding=1, norm=False,
                                                                                   act=False))
        self.out_proj = conv1x1(b1, out_channels)

    def forward(self, image: Tensor) -> list[Tensor]:
        f1 = self.encoder1(image)  # 1/2, b
        f2 = self.encoder2(f1)  # 1/2, b
        f3 = self.encoder3(f2)  # 1/4, 2b
        f4 = self.encoder4(f3)  # 1/8, 4b

        latent4 = self.decoder4_1(f4)
        latent3 = self.decoder3_2(self.decoder3_1(f3) + _upsample(latent4, f3.shape[-2:]))
        latent2 = self.decoder2_2(self.decoder2_1(f2) + _upsample(latent3, f2.shape[-2:]))
        latent1 = self.decoder1_1(f1) + latent2  # both at 1/2
        latent1 = self.out_proj(self.decoder1_2(_upsample(latent1, image.shape[-2:])))
        return [latent1, latent2, latent3, latent4]
