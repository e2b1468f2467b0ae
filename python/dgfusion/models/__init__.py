"""Detectors: BEVFusion baseline and (in ``models.instance``) DGFusion."""

from __future__ import annotations

from torch import nn

from dgfusion.models.bevfusion import BEVFusion


def build_detector(cfg) -> nn.Module:
    """BEVFusion when ``cfg.dgfusion`` is None, else DGFusion (imported lazily)."""
    if cfg.dgfusion is None:
        return BEVFusion(cfg)
    from dgfusion.models.instance.dgfusion import DGFusion

    return DGFusion(cfg)


__all__ = ["BEVFusion", "build_detector"]
