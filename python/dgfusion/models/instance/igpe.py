"""Old path of :mod:`dgfusion.models.dgfusion.igpe`."""

from dgfusion.models.dgfusion.igpe import IGPE, distance_weights

__all__ = ["IGPE", "distance_weights"]
