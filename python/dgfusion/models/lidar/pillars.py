"""PointPillars LiDAR encoder: pillar feature net, scatter to BEV, a few dense convs.

No sparse convolution, so it runs anywhere; the CPU configs use it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dgfusion.models.config import LidarEncoderConfig


def decorate_pillar_points(
    voxels: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor, point_cloud_range, voxel_size
) -> torch.Tensor:
    """PointPillars point decorations.

    ``voxels (M, P, C)`` with x, y, z first (padded rows are zero), ``num_points (M,)``,
    ``coords (M, 4)`` ``(b, z, y, x)``. Returns ``(M, P, C + 6)``: the raw features,
    the offset from the pillar's point mean (3) and from the pillar centre (3);
    padded rows are zeroed.
    """
    n = num_points.clamp(min=1).to(voxels.dtype).view(-1, 1, 1)
    mask = (torch.arange(voxels.shape[1], device=voxels.device).view(1, -1) < num_points.view(-1, 1)).unsqueeze(-1)
    xyz = voxels[..., :3]
    mean = (xyz * mask).sum(dim=1, keepdim=True) / n
    size = torch.tensor(voxel_size, dtype=voxels.dtype, device=voxels.device)
    origin = torch.tensor(point_cloud_range[:3], dtype=voxels.dtype, device=voxels.device)
    centre = (coords[:, [3, 2, 1]].to(voxels.dtype) + 0.5) * size + origin  # (M, 3) x, y, z
    feats = torch.cat((voxels, xyz - mean, xyz - centre.unsqueeze(1)), dim=-1)
    return feats * mask


class PillarFeatureNet(nn.Module):
    """Linear + BN + ReLU per decorated point, max over the pillar: ``(M, P, C_in) -> (M, C)``."""

    def __init__(self, in_channels: int, out_channels: int, momentum: float = 0.01):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=momentum)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        x = self.linear(feats)
        x = self.norm(x.flatten(0, 1)).view_as(x).relu()
        return x.max(dim=1).values


def scatter_to_bev(features: torch.Tensor, coords: torch.Tensor, batch_size: int, ny: int, nx: int) -> torch.Tensor:
    """Pillar features ``(M, C)`` at ``coords (M, 4)`` ``(b, z, y, x)`` -> dense ``(B, C, ny, nx)``."""
    c = features.shape[1]
    flat = (coords[:, 0].long() * ny + coords[:, 2].long()) * nx + coords[:, 3].long()
    canvas = features.new_zeros(batch_size * ny * nx, c)
    canvas = canvas.index_copy(0, flat, features)
    return canvas.view(batch_size, ny, nx, c).permute(0, 3, 1, 2).contiguous()


def conv_bn_relu(cin: int, cout: int, stride: int = 1, momentum: float = 0.01) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=momentum),
        nn.ReLU(inplace=True),
    )


class PointPillarsEncoder(nn.Module):
    """Voxels of one z-slice (pillars) -> ``F_L (B, out_channels, ny / stride, nx / stride)``."""

    def __init__(self, cfg: LidarEncoderConfig, point_cloud_range, voxel_size):
        super().__init__()
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.voxel_size = tuple(float(v) for v in voxel_size)
        self.nx = int(round((self.point_cloud_range[3] - self.point_cloud_range[0]) / self.voxel_size[0]))
        self.ny = int(round((self.point_cloud_range[4] - self.point_cloud_range[1]) / self.voxel_size[1]))
        m = cfg.norm_momentum
        self.pfn = PillarFeatureNet(cfg.in_channels + 6, cfg.pfn_channels, m)
        layers = [conv_bn_relu(cfg.pfn_channels, cfg.pfn_channels, 2, m) for _ in range(int(math.log2(cfg.output_stride)))]
        layers.append(conv_bn_relu(cfg.pfn_channels, cfg.out_channels, 1, m))
        self.convs = nn.Sequential(*layers)
        self.out_channels = cfg.out_channels

    def forward(self, voxels: torch.Tensor, coords: torch.Tensor, num_points: torch.Tensor, batch_size: int) -> torch.Tensor:
        """``voxels (M, P, C_in)``, ``coords (M, 4)`` ``(b, z, y, x)``, ``num_points (M,)`` -> ``F_L``."""
        feats = decorate_pillar_points(voxels, num_points, coords, self.point_cloud_range, self.voxel_size)
        bev = scatter_to_bev(self.pfn(feats), coords, batch_size, self.ny, self.nx)
        return self.convs(bev)
