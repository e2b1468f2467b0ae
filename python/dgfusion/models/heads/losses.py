"""Focal losses of the TransFusion and CenterPoint heads (mmdetection / CenterPoint definitions)."""

from __future__ import annotations

import torch

# Keeps the logs finite for probabilities 0 and 1; a no-op on clamp_sigmoid's float32 range.
_EPS = 1e-12


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Element-wise sigmoid focal loss (Lin et al.); ``targets`` in {0, 1}, same shape as ``logits``."""
    p = logits.sigmoid()
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def gaussian_focal_positive(pred: torch.Tensor, alpha: float = 2.0) -> torch.Tensor:
    """Element-wise positive term ``-log(p) (1 - p)^alpha`` of the Gaussian focal loss; ``pred`` probabilities."""
    return -(pred + _EPS).log() * (1 - pred).pow(alpha)


def gaussian_focal_negative(pred: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, gamma: float = 4.0) -> torch.Tensor:
    """Element-wise negative term ``-log(1 - p) p^alpha (1 - target)^gamma`` (0 at the peaks, target 1)."""
    return -(1 - pred + _EPS).log() * pred.pow(alpha) * (1 - target).pow(gamma)


def gaussian_focal_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, gamma: float = 4.0) -> torch.Tensor:
    """Element-wise CenterNet focal loss on a Gaussian heatmap: ``pred`` probabilities, ``target`` in [0, 1]
    (peaks exactly 1 are positives; negatives are down-weighted by ``(1 - target)^gamma``)."""
    pos = target.eq(1).to(pred.dtype)
    return gaussian_focal_positive(pred, alpha) * pos + gaussian_focal_negative(pred, target, alpha, gamma) * (1 - pos)


def clamp_sigmoid(logits: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    return logits.sigmoid().clamp(eps, 1 - eps)
