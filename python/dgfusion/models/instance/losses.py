"""Old path of :mod:`dgfusion.models.dgfusion.losses`."""

from dgfusion.models.dgfusion.losses import CosineLoss, cosine_pair_loss

__all__ = ["CosineLoss", "cosine_pair_loss"]
