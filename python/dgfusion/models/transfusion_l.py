"""TransFusion-L (Bai et al., 2022): the LiDAR-only detector that BEVFusion's LiDAR side is.

LiDAR encoder, BEV backbone, TransFusion head, built by the same builders as in
:class:`~dgfusion.models.bevfusion.BEVFusion` and held under the same attribute names
(``lidar_encoder``, ``bev_backbone``, ``head``), so a checkpoint of one initialises
the shared parts of the other key for key (``dgfusion train --init-from``). The BEV
backbone reads ``F_L (B, lidar.out_channels, H, W)`` where BEVFusion's reads the fused
map ``(B, fuser.out_channels, H, W)``: the named configs keep the two widths equal, so
the backbone's weights have the same shapes in both. Stage 1 of the paper's recipe
trains this detector; stage 2 starts BEVFusion and DGFusion from it.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from dgfusion.conventions import BevGrid
from dgfusion.models.bev_backbone import BevBackbone
from dgfusion.models.config import ModelConfig, as_model_config, check_model_config, lidar_bev_grid
from dgfusion.models.heads import TransFusionHead
from dgfusion.models.lidar import build_lidar_encoder
from dgfusion.structures import Batch, Detections


class TransFusionL(nn.Module):
    """``forward(batch)``: weighted losses ``dict[str, Tensor]`` in training mode, ``list[Detections]``
    in eval mode. The batch's camera tensors are not read (they may hold no cameras)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg = as_model_config(cfg)
        if cfg.camera is not None:
            raise ValueError("TransFusionL: cfg.camera is set (that config describes a camera + LiDAR detector)")
        check_model_config(cfg)
        self.cfg = cfg = copy.deepcopy(cfg)  # as BEVFusion: later edits of cfg leave the model alone
        self.bev_grid: BevGrid = lidar_bev_grid(cfg)
        self.lidar_encoder = build_lidar_encoder(cfg.lidar, cfg.point_cloud_range, cfg.voxel_size)
        self.bev_backbone = BevBackbone(cfg.lidar.out_channels, cfg.backbone)
        self.head = TransFusionHead(self.bev_backbone.out_channels, cfg.head, self.bev_grid, cfg.point_cloud_range)

    def extract_lidar(self, batch: Batch) -> torch.Tensor:
        """``F_L (B, C_L, H, W)`` from the batch's voxels."""
        return self.lidar_encoder(batch.voxels, batch.voxel_coords, batch.voxel_num_points, batch.batch_size)

    def forward(self, batch: Batch) -> dict[str, torch.Tensor] | list[Detections]:
        preds = self.head(self.bev_backbone(self.extract_lidar(batch)))
        if not self.training:
            return self.head.decode(preds)
        return self.head.loss(preds, batch.gt_boxes, batch.gt_labels)
