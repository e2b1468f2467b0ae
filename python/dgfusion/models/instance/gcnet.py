"""Old path of :mod:`dgfusion.models.dgfusion.gcnet`."""

from dgfusion.models.dgfusion.gcnet import GlobalContext

__all__ = ["GlobalContext"]
