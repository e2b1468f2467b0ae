"""FPN neck: top-down fusion of the backbone levels, returning one level."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(cin: int, cout: int, kernel: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FPN(nn.Module):
    """Lateral 1x1 convs, top-down nearest upsampling + add, a 3x3 conv on level ``out_level``.

    ``forward(list of (B', C_i, H_i, W_i)) -> (B', out_channels, H_out, W_out)``;
    only the level the view transform lifts is computed (coarser levels still feed it).
    """

    def __init__(self, in_channels: list[int], out_channels: int, out_level: int):
        super().__init__()
        self.out_level = out_level
        self.lateral = nn.ModuleList(conv_bn_relu(c, out_channels, 1) for c in in_channels[out_level:])
        self.output = conv_bn_relu(out_channels, out_channels, 3)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        levels = [lat(f) for lat, f in zip(self.lateral, feats[self.out_level :])]
        x = levels[-1]
        for lower in reversed(levels[:-1]):
            x = lower + F.interpolate(x, size=lower.shape[-2:], mode="nearest")
        return self.output(x)
