"""Old path of :mod:`dgfusion.models.dgfusion.config`."""

from dgfusion.models.dgfusion.config import (
    CENTERPOINT_TASKS,
    GROUPINGS,
    KEY_SAMPLES,
    DGFusionConfig,
    GroupingStrategy,
    KeySampleStrategy,
)

__all__ = ["CENTERPOINT_TASKS", "DGFusionConfig", "GROUPINGS", "GroupingStrategy", "KEY_SAMPLES", "KeySampleStrategy"]
