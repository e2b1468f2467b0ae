"""LiDAR encoders: ``Batch`` voxels -> ``F_L (B, C, H, W)`` on the model's BEV grid."""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from dgfusion.models.config import LidarEncoderConfig
from dgfusion.models.lidar.pillars import PointPillarsEncoder
from dgfusion.models.lidar.voxelnet import VoxelNetEncoder
from dgfusion.models.lidar.voxelres import VoxelResBackbone8x

# ``lidar.type`` -> (the config type its builder takes, builder(cfg, point_cloud_range, voxel_size)).
LIDAR_ENCODERS: dict[str, tuple[type, Callable[..., nn.Module]]] = {
    "voxelnet": (LidarEncoderConfig, VoxelNetEncoder),
    "voxelres": (LidarEncoderConfig, VoxelResBackbone8x),
    "pillars": (LidarEncoderConfig, PointPillarsEncoder),
}


def build_lidar_encoder(cfg: LidarEncoderConfig, point_cloud_range, voxel_size) -> nn.Module:
    """The encoder named by ``cfg.type``; all expose ``forward(voxels, coords, num_points, batch_size)``."""
    if cfg.type not in LIDAR_ENCODERS:
        raise ValueError(f"lidar.type: unknown encoder {cfg.type!r} (known: {', '.join(LIDAR_ENCODERS)})")
    config_type, build = LIDAR_ENCODERS[cfg.type]
    if not isinstance(cfg, config_type):
        raise TypeError(f"lidar.type {cfg.type!r} takes a {config_type.__name__}, got {type(cfg).__name__}")
    return build(cfg, point_cloud_range, voxel_size)


__all__ = ["LIDAR_ENCODERS", "build_lidar_encoder"]
