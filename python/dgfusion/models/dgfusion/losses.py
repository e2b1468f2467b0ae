"""DGFusion's extra losses: the cosine EIP loss with its historical maximum.

The total loss is ``L = l1 L_H + l2 L_L + l3 L_C + l4 L_Cos``; the proposal losses
``L_L``, ``L_C`` are :meth:`CenterPointHead.loss`, the weighting is done in
:class:`dgfusion.models.dgfusion.detector.DGFusion`.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


def cosine_pair_loss(lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    """Mean of ``1 - cos(lidar_i, camera_i)`` over ``N >= 1`` pairs of ``(N, C)`` features."""
    if lidar.shape != camera.shape or lidar.shape[0] == 0:
        raise ValueError(f"cosine_pair_loss: expected two equal (N >= 1, C) shapes, got {tuple(lidar.shape)}, {tuple(camera.shape)}")
    return (1 - F.cosine_similarity(lidar.float(), camera.float(), dim=1, eps=1e-8)).mean()


class CosineLoss(nn.Module):
    """``L_Cos`` over the EIP pairs of a batch; the historical maximum when there are none.

    The pairs are ``(Point_Squeeze(I_L^i), I_C^i[:C_C])`` from :class:`PGIE` (see there
    for why); the mean runs over all EIP pairs of the batch.

    The maximum (starts at 0) is the buffer ``historical_max``: saved in
    checkpoints, updated in training mode only, and max-reduced across ranks when
    ``torch.distributed`` is initialised (every rank takes part in the reduction at
    every training step, so the ranks agree even when only some have EIP). A batch
    without EIP gets the maximum as a constant (no gradient).
    """

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("historical_max", torch.zeros(()))

    def forward(self, lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """``lidar (N_E, C)``, ``camera (N_E, C)`` -> scalar loss."""
        loss = cosine_pair_loss(lidar, camera) if lidar.shape[0] > 0 else None
        if self.training:
            candidate = self.historical_max if loss is None else torch.maximum(self.historical_max, loss.detach())
            candidate = candidate.clone()
            if dist.is_available() and dist.is_initialized():
                dist.all_reduce(candidate, op=dist.ReduceOp.MAX)
            self.historical_max.copy_(candidate)
        return self.historical_max.clone() if loss is None else loss
