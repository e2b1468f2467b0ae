"""Old path of :mod:`dgfusion.models.dgfusion.pgie`."""

from dgfusion.models.dgfusion.pgie import PGIE, PGIEOutput, add_at_cells, unchanged_map

__all__ = ["PGIE", "PGIEOutput", "add_at_cells", "unchanged_map"]
