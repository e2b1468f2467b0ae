"""Old path of the heads' focal losses and Gaussian targets (:mod:`dgfusion.models.heads.losses`,
:mod:`dgfusion.models.heads.targets`)."""

from dgfusion.models.heads.losses import clamp_sigmoid, gaussian_focal_loss, sigmoid_focal_loss
from dgfusion.models.heads.targets import draw_gaussian, gaussian_radius

__all__ = ["clamp_sigmoid", "draw_gaussian", "gaussian_focal_loss", "gaussian_radius", "sigmoid_focal_loss"]
