"""VoxelNet LiDAR encoder (TransFusion-L / BEVFusion ``SparseEncoder``).

Mean voxel features, a sparse 3D residual encoder (submanifold basic blocks, a
stride-2 sparse conv closing every stage but the last: stride 8 with four
stages), a final z-only stride-2 conv, and height compression ``(B, C, D, H, W)
-> (B, C * D, H, W)``. Tensors are in spconv's ``(z, y, x)`` order, the order of
``Batch.voxel_coords``. The z extent of the sparse grid is ``nz + 1`` as in
mmdetection3d (41 for 40 voxels), which compresses to height 2.
"""

from __future__ import annotations

import torch
from torch import nn

# compressed_height lives with the config, whose check needs it; re-exported here (its old home).
from dgfusion.models.config import LidarEncoderConfig, compressed_height


def _spconv():
    try:
        import spconv.pytorch as spconv
    except ImportError as exc:  # optional extra
        raise ImportError(
            "lidar.type 'voxelnet' needs spconv (pip install spconv-cu120 or spconv for CPU); "
            "use lidar.type 'pillars' without it"
        ) from exc
    _allow_cpu_backward()
    return spconv


def _allow_cpu_backward() -> None:
    """spconv 2.3's sparse-conv backward asks torch for the current CUDA stream even for CPU
    tensors, which raises on a machine without a GPU, so the voxelnet encoder could not train
    on a CPU. Its CPU kernels ignore the stream: without CUDA, hand them stream 0."""
    import spconv.pytorch.ops as sp_ops

    original = sp_ops.get_current_stream
    if getattr(original, "_dgfusion_cpu_safe", False):
        return

    def current_stream() -> int:
        return original() if torch.cuda.is_available() else 0

    current_stream._dgfusion_cpu_safe = True  # type: ignore[attr-defined]
    sp_ops.get_current_stream = current_stream


def sparse_shape(point_cloud_range, voxel_size) -> list[int]:
    """The sparse grid ``[nz + 1, ny, nx]`` of the range (one extra z slice, as mmdetection3d
    and OpenPCDet: 41 for 40 voxels)."""
    pcr = [float(v) for v in point_cloud_range]
    nx, ny, nz = (int(round((pcr[i + 3] - pcr[i]) / voxel_size[i])) for i in range(3))
    return [nz + 1, ny, nx]


def input_block(spconv, cfg: LidarEncoderConfig) -> "SparseConvBlock":
    """The first submanifold conv (``in_channels -> base_channels``) with its norm and ReLU."""
    conv = spconv.SubMConv3d(cfg.in_channels, cfg.base_channels, 3, padding=1, bias=False, indice_key="subm1")
    return SparseConvBlock(conv, cfg.base_channels, cfg.norm_momentum)


def mean_voxel_features(voxels: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
    """Mean of the valid points per voxel: ``(M, P, C), (M,) -> (M, C)`` (padded rows are zero)."""
    return voxels.sum(dim=1) / num_points.clamp(min=1).to(voxels.dtype).unsqueeze(1)


def _norm(c: int, momentum: float) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(c, eps=1e-3, momentum=momentum)


class SparseConvBlock(nn.Module):
    """A sparse or submanifold conv, BN and ReLU on a ``SparseConvTensor``."""

    def __init__(self, conv: nn.Module, channels: int, momentum: float):
        super().__init__()
        self.conv = conv
        self.bn = _norm(channels, momentum)

    def forward(self, x):
        x = self.conv(x)
        return x.replace_feature(self.bn(x.features).relu())


class SparseBasicBlock(nn.Module):
    """Residual block of two submanifold 3x3x3 convs."""

    def __init__(self, channels: int, indice_key: str, momentum: float):
        super().__init__()
        spconv = _spconv()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = _norm(channels, momentum)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = _norm(channels, momentum)

    def forward(self, x):
        out = self.conv1(x)
        out = out.replace_feature(self.bn1(out.features).relu())
        out = self.conv2(out)
        return out.replace_feature((self.bn2(out.features) + x.features).relu())


class VoxelNetEncoder(nn.Module):
    """Voxels -> ``F_L (B, encoder_channels[-1][-1] * D_out, ny / 8, nx / 8)``."""

    def __init__(self, cfg: LidarEncoderConfig, point_cloud_range, voxel_size):
        super().__init__()
        spconv = _spconv()
        self.sparse_shape = sparse_shape(point_cloud_range, voxel_size)
        base, m = cfg.base_channels, cfg.norm_momentum
        self.conv_input = input_block(spconv, cfg)
        stages = []
        cin = base
        last = len(cfg.encoder_channels) - 1
        for i, channels in enumerate(cfg.encoder_channels):
            blocks = []
            for j, cout in enumerate(channels):
                if j == len(channels) - 1 and i != last:
                    zp = cfg.encoder_z_paddings[i]
                    conv = spconv.SparseConv3d(cin, cout, 3, stride=2, padding=(zp, 1, 1), bias=False, indice_key=f"spconv{i + 2}")
                    blocks.append(SparseConvBlock(conv, cout, m))
                else:
                    if cin != cout:
                        raise ValueError(f"lidar.encoder_channels[{i}][{j}]: a residual block keeps {cin} channels, got {cout}")
                    blocks.append(SparseBasicBlock(cout, f"subm{i + 1}", m))
                cin = cout
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.conv_out = SparseConvBlock(
            spconv.SparseConv3d(cin, cin, (3, 1, 1), stride=(2, 1, 1), bias=False, indice_key="spconv_down2"), cin, m
        )
        self.out_channels = cfg.out_channels

    def forward(self, voxels: torch.Tensor, coords: torch.Tensor, num_points: torch.Tensor, batch_size: int) -> torch.Tensor:
        """``voxels (M, P, C_in)``, ``coords (M, 4)`` int ``(b, z, y, x)``, ``num_points (M,)`` -> ``F_L``."""
        spconv = _spconv()
        x = spconv.SparseConvTensor(
            mean_voxel_features(voxels, num_points), coords.int().contiguous(), self.sparse_shape, batch_size
        )
        x = self.conv_input(x)
        for stage in self.stages:
            x = stage(x)
        dense = self.conv_out(x).dense()  # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w)
