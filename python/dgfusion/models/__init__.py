"""Detectors: the LiDAR-only TransFusion-L, the BEVFusion baseline and (in ``models.dgfusion``) DGFusion.

By pipeline stage: ``lidar/`` and ``camera/`` encoders, ``fuser``, ``bev_backbone``,
``heads/`` (TransFusion, CenterPoint and their targets, losses and peaks), the
DGFusion modules in ``dgfusion/``; ``config`` holds the stages' configs.
"""

from __future__ import annotations

from torch import nn

from dgfusion.models.bevfusion import BEVFusion
from dgfusion.models.config import ModelConfig, as_model_config
from dgfusion.models.transfusion_l import TransFusionL


def build_detector(cfg: ModelConfig) -> nn.Module:
    """TransFusion-L when ``cfg.camera`` is None, BEVFusion when ``cfg.dgfusion`` is None,
    else DGFusion (imported lazily).

    A ``DetectorConfig`` is taken too, as before the model took only its parts: its ``model``.
    """
    cfg = as_model_config(cfg)
    if cfg.camera is None:
        return TransFusionL(cfg)
    if cfg.dgfusion is None:
        return BEVFusion(cfg)
    from dgfusion.models.dgfusion.detector import DGFusion

    return DGFusion(cfg)


__all__ = ["BEVFusion", "ModelConfig", "TransFusionL", "build_detector"]
