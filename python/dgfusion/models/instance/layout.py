"""Old path of :mod:`dgfusion.models.heads.layout`."""

from dgfusion.models.heads.layout import conv2d, memory_format_of

__all__ = ["conv2d", "memory_format_of"]
