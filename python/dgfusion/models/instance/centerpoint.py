"""Old path of :mod:`dgfusion.models.heads.centerpoint`."""

from dgfusion.models.heads.centerpoint import (
    HEATMAP_PRIOR_BIAS,
    LOG_DIM_LIMIT,
    REGRESSION_HEADS,
    CenterPointHead,
    Proposals,
    TaskTargets,
    decode_proposals,
    regression_at_cells,
    heatmap_focal_loss as gaussian_focal_loss,
)
from dgfusion.models.heads.peaks import dense_class_peaks, local_max
from dgfusion.models.heads.targets import draw_gaussians, gaussian_radius

__all__ = [
    "CenterPointHead",
    "HEATMAP_PRIOR_BIAS",
    "LOG_DIM_LIMIT",
    "Proposals",
    "REGRESSION_HEADS",
    "TaskTargets",
    "decode_proposals",
    "dense_class_peaks",
    "draw_gaussians",
    "gaussian_focal_loss",
    "gaussian_radius",
    "local_max",
    "regression_at_cells",
]
