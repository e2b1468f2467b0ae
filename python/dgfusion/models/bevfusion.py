"""BEVFusion (Liu et al., MIT): LiDAR + camera BEV encoders, ConvFuser, SECOND BEV backbone, TransFusion head.

The stages are separate methods so DGFusion can subclass the detector and
override :meth:`BEVFusion.enhance`. Shapes, all on :attr:`BEVFusion.bev_grid`
(``H x W``): ``F_L (B, lidar.out_channels, H, W)``, ``F_C (B, camera.out_channels,
H, W)``, fused ``(B, fuser.out_channels, H, W)``, backbone output ``(B,
sum(backbone.num_upsample_filters), H, W)``.

Choices where the sources leave room: ``F_C`` is pooled on the LSS grid and
downsampled onto the LiDAR grid (checked to coincide by
:func:`~dgfusion.models.config.check_model_config`); the fuser concatenates
camera first (BEVFusion's order); the head works on that same grid (the SECONDFPN
brings every stage back to stride 1), so ``bev_grid`` is the grid of ``F_L``,
``F_C`` and the head alike.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from dgfusion.conventions import BevGrid
from dgfusion.models.bev_backbone import BevBackbone
from dgfusion.models.camera import CameraEncoder
from dgfusion.models.config import ModelConfig, as_model_config, check_model_config, lidar_bev_grid
from dgfusion.models.fuser import ConvFuser
from dgfusion.models.heads import TransFusionHead
from dgfusion.models.lidar import build_lidar_encoder
from dgfusion.structures import Batch, Detections


class BEVFusion(nn.Module):
    """``forward(batch)``: weighted losses ``dict[str, Tensor]`` in training mode, ``list[Detections]`` in eval mode."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg = as_model_config(cfg)
        check_model_config(cfg)
        # A copy: the model must not change when the caller edits cfg for the next ablation.
        self.cfg = cfg = copy.deepcopy(cfg)
        self.bev_grid: BevGrid = lidar_bev_grid(cfg)
        self.lidar_encoder = build_lidar_encoder(cfg.lidar, cfg.point_cloud_range, cfg.voxel_size)
        self.camera_encoder = CameraEncoder(cfg.camera, tuple(cfg.image_size))
        self.fuser = ConvFuser(cfg.camera.out_channels, cfg.lidar.out_channels, cfg.fuser.out_channels)
        self.bev_backbone = BevBackbone(cfg.fuser.out_channels, cfg.backbone)
        self.head = TransFusionHead(self.bev_backbone.out_channels, cfg.head, self.bev_grid, cfg.point_cloud_range)

    def extract_lidar(self, batch: Batch) -> torch.Tensor:
        """``F_L (B, C_L, H, W)`` from the batch's voxels."""
        return self.lidar_encoder(batch.voxels, batch.voxel_coords, batch.voxel_num_points, batch.batch_size)

    def extract_camera(self, batch: Batch) -> torch.Tensor:
        """``F_C (B, C_C, H, W)`` from the batch's images and calibration."""
        return self.camera_encoder(batch)

    def enhance(self, lidar: torch.Tensor, camera: torch.Tensor, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Identity for the baseline; DGFusion enhances both maps here and returns its auxiliary losses."""
        return lidar, camera, {}

    def fuse(self, lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """ConvFuser of ``F_C`` and ``F_L`` -> ``(B, fuser.out_channels, H, W)``."""
        return self.fuser(camera, lidar)

    def forward(self, batch: Batch) -> dict[str, torch.Tensor] | list[Detections]:
        lidar = self.extract_lidar(batch)
        camera = self.extract_camera(batch)
        lidar, camera, aux = self.enhance(lidar, camera, batch)
        preds = self.head(self.bev_backbone(self.fuse(lidar, camera)))
        if not self.training:
            return self.head.decode(preds)
        losses = self.head.loss(preds, batch.gt_boxes, batch.gt_labels)
        losses.update(aux)
        return losses
