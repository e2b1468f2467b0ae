"""Detection heads."""

from dgfusion.models.heads.transfusion import TransFusionHead

__all__ = ["TransFusionHead"]
