"""ConvFuser: concatenate the camera and LiDAR BEV maps, 3x3 conv, BN, ReLU."""

from __future__ import annotations

import torch
from torch import nn


class ConvFuser(nn.Module):
    """``F_C (B, C_C, H, W)``, ``F_L (B, C_L, H, W)`` -> ``(B, out_channels, H, W)`` (camera first, as BEVFusion)."""

    def __init__(self, camera_channels: int, lidar_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(camera_channels + lidar_channels, out_channels, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        if camera.shape[-2:] != lidar.shape[-2:]:
            raise ValueError(f"ConvFuser: F_C {tuple(camera.shape)} and F_L {tuple(lidar.shape)} grids differ")
        return self.norm(self.conv(torch.cat((camera, lidar), dim=1))).relu()
