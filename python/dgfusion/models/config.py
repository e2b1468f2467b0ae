"""Configs of the BEVFusion stages: encoders, fuser, BEV backbone, TransFusion head."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class LidarEncoderConfig:
    """``voxelnet`` (sparse 3D, spconv) or ``pillars`` (dense, CPU-friendly), giving ``F_L``."""

    type: Literal["voxelnet", "pillars"] = "pillars"
    out_channels: int = 256  # C_L
    output_stride: int = 8


@dataclass
class CameraEncoderConfig:
    """timm backbone + FPN + LSS depth view transform, giving ``F_C`` on the LiDAR grid."""

    backbone: str = "resnet18"
    pretrained_path: str | None = None
    out_channels: int = 80  # C_C
    depth_bins: tuple[float, float, float] = (1.0, 60.0, 0.5)
    xbound: tuple[float, float, float] = (-54.0, 54.0, 0.3)
    ybound: tuple[float, float, float] = (-54.0, 54.0, 0.3)
    zbound: tuple[float, float, float] = (-10.0, 10.0, 20.0)
    use_depth_hints: bool = False


@dataclass
class FuserConfig:
    """ConvFuser: concat, 3x3 conv, BN, ReLU."""

    out_channels: int = 256


@dataclass
class BevBackboneConfig:
    """SECOND backbone + SECONDFPN neck on the fused BEV map."""

    layer_nums: tuple[int, ...] = (5, 5)
    layer_strides: tuple[int, ...] = (1, 2)
    num_filters: tuple[int, ...] = (128, 256)
    upsample_strides: tuple[int, ...] = (1, 2)
    num_upsample_filters: tuple[int, ...] = (256, 256)


@dataclass
class HeadConfig:
    """TransFusion head."""

    num_proposals: int = 200
    hidden_channels: int = 128
    num_heads: int = 8
    ffn_channels: int = 256
    nms_kernel_size: int = 3
    score_threshold: float = 0.0
