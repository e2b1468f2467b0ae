"""Losses and target helpers of the TransFusion head (mmdetection / CenterPoint definitions)."""

from __future__ import annotations

import math

import torch


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Element-wise sigmoid focal loss (Lin et al.); ``targets`` in {0, 1}, same shape as ``logits``."""
    p = logits.sigmoid()
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def gaussian_focal_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, gamma: float = 4.0) -> torch.Tensor:
    """Element-wise CenterNet focal loss on a Gaussian heatmap: ``pred`` probabilities, ``target`` in [0, 1]
    (peaks exactly 1 are positives; negatives are down-weighted by ``(1 - target)^gamma``)."""
    eps = 1e-12
    pos = target.eq(1).to(pred.dtype)
    neg_weights = (1 - target).pow(gamma)
    pos_loss = -(pred + eps).log() * (1 - pred).pow(alpha) * pos
    neg_loss = -(1 - pred + eps).log() * pred.pow(alpha) * neg_weights * (1 - pos)
    return pos_loss + neg_loss


def clamp_sigmoid(logits: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    return logits.sigmoid().clamp(eps, 1 - eps)


def gaussian_radius(height: float, width: float, min_overlap: float = 0.1) -> float:
    """CenterPoint's Gaussian radius (cells) for a box of ``height x width`` cells: the largest corner shift
    that keeps IoU >= ``min_overlap`` in the three CornerNet cases."""
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(b1 * b1 - 4 * a1 * c1, 0.0))) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(max(b3 * b3 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: torch.Tensor, row: int, col: int, radius: int) -> None:
    """In place: ``heatmap (H, W) = max(heatmap, G)`` with ``G`` a Gaussian of sigma ``(2 r + 1) / 6``
    centred (value 1) at cell ``(row, col)``, truncated at ``radius``."""
    h, w = heatmap.shape
    sigma = (2 * radius + 1) / 6
    r = torch.arange(-radius, radius + 1, dtype=heatmap.dtype, device=heatmap.device)
    g = torch.exp(-(r.view(-1, 1) ** 2 + r.view(1, -1) ** 2) / (2 * sigma * sigma))
    top, bottom = min(row, radius), min(h - row, radius + 1)
    left, right = min(col, radius), min(w - col, radius + 1)
    if top + bottom <= 0 or left + right <= 0:
        return
    region = heatmap[row - top : row + bottom, col - left : col + right]
    patch = g[radius - top : radius + bottom, radius - left : radius + right]
    torch.maximum(region, patch, out=region)
