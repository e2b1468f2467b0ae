"""Heatmap peaks of the TransFusion and CenterPoint heads: max-pool NMS in torch ops (any device).

On the CPU the CenterPoint head finds and ranks its peaks in one Rust pass instead
(:func:`dgfusion.ops.heatmap_peaks`), with the same result.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def local_max(heat: torch.Tensor, kernel: int) -> torch.Tensor:
    """``F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)`` of ``heat (B, C, H, W)`` (odd ``kernel``).

    As two separable passes of elementwise maxima of shifted views (exactly the same
    values); on the CPU this is ~15x faster than max_pool2d's kernel. In place on its
    buffers, so without autograd.
    """
    r = kernel // 2
    if r == 0:
        return heat
    h, w = heat.shape[-2:]
    padded = F.pad(heat, (r, r, r, r), value=float("-inf"))
    rows = torch.maximum(padded[..., 0:h, :], padded[..., 1 : 1 + h, :])
    for i in range(2, kernel):
        torch.maximum(rows, padded[..., i : i + h, :], out=rows)
    out = torch.maximum(rows[..., 0:w], rows[..., 1 : 1 + w])
    for j in range(2, kernel):
        torch.maximum(out, rows[..., j : j + w], out=out)
    return out


def local_maxima(heat: torch.Tensor, kernel: int, exempt_labels: tuple[int, ...] = (), suppress_border: bool = False) -> torch.Tensor:
    """Zeroes every non-maximum of ``heat (B, K, H, W)`` within a ``kernel`` window (max-pool NMS).

    Classes in ``exempt_labels`` (small objects: pedestrian, traffic cone) keep every cell, as TransFusion.
    With ``suppress_border`` the cells within ``kernel // 2`` of the border are zeroed as well
    (OpenPCDet and BEVFusion pool without padding and compare the border with 0).
    """
    if kernel <= 1:
        return heat
    with torch.no_grad():  # the mask has no gradient; heat * keep keeps heat's
        keep = heat == local_max(heat, kernel)
    if suppress_border:
        pad = kernel // 2
        inner = torch.zeros_like(keep)
        inner[..., pad : heat.shape[-2] - pad, pad : heat.shape[-1] - pad] = True
        keep &= inner
    for label in exempt_labels:
        if label < heat.shape[1]:
            keep[:, label] = True
    return heat * keep


def dense_class_peaks(heat: torch.Tensor, kernel: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``topk(local_maxima(sigmoid(heat)))`` per map of ``heat (B, C, H, W)``: the top ``k`` scores
    ``(B, C, k)`` and their flat cells, CenterPoint's decoding in torch ops (any device)."""
    b, c, h, w = heat.shape
    scores = local_maxima(heat.sigmoid(), kernel)
    return scores.reshape(b, c, h * w).topk(min(k, h * w), dim=2)
