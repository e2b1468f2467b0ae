"""Old path of :mod:`dgfusion.models.dgfusion.detector`."""

from dgfusion.models.dgfusion.detector import INSTANCE_LOSS_KEYS, DGFusion

__all__ = ["DGFusion", "INSTANCE_LOSS_KEYS"]
