"""Heatmap targets of the TransFusion and CenterPoint heads: CenterPoint's Gaussian radius and Gaussians."""

from __future__ import annotations

import torch


def gaussian_radius(height: torch.Tensor | float, width: torch.Tensor | float, min_overlap: float = 0.1) -> torch.Tensor | float:
    """CenterPoint's (CornerNet's) radius rule for box sizes in cells: ``(M,)`` -> ``(M,)`` in their
    dtype, or two floats -> a float (computed in float64).

    The smallest of the three radii at which a box with shifted corners keeps IoU >=
    ``min_overlap``, with CenterPoint's exact formulas (``(b + sqrt(b^2 - 4ac)) / 2``).
    The discriminants are non-negative for ``min_overlap`` in [0, 1]; the clamp only
    keeps rounding at 0 from giving NaN.
    """
    if not isinstance(height, torch.Tensor) and not isinstance(width, torch.Tensor):
        as64 = [torch.tensor(float(v), dtype=torch.float64) for v in (height, width)]
        return float(gaussian_radius(*as64, min_overlap))
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt((b1**2 - 4 * c1).clamp_min(0))) / 2
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + torch.sqrt((b2**2 - 16 * c2).clamp_min(0))) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + torch.sqrt((b3**2 - 4 * a3 * c3).clamp_min(0))) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_gaussians(
    rows: torch.Tensor, cols: torch.Tensor, radius: torch.Tensor, classes: torch.Tensor, num_classes: int, height: int, width: int
) -> torch.Tensor:
    """Max of CenterPoint's truncated Gaussians, one per object -> float32 ``(num_classes, H, W)``.

    Object ``m`` puts ``exp(-(dr^2 + dc^2) / (2 sigma^2))``, ``sigma = (2 r + 1) / 6``,
    on the cells within ``|dr|, |dc| <= r`` of its integer centre ``(rows[m], cols[m])``
    (value exactly 1 there) in map ``classes[m]``. ``2 sigma^2`` is computed in float64
    and rounded once.
    """
    heatmap = torch.zeros((num_classes, height * width), dtype=torch.float32, device=rows.device)
    if rows.numel() == 0:
        return heatmap.reshape(num_classes, height, width)
    r = torch.arange(height, device=rows.device).view(1, height, 1)
    c = torch.arange(width, device=rows.device).view(1, 1, width)
    dr = r - rows.view(-1, 1, 1)
    dc = c - cols.view(-1, 1, 1)
    rad = radius.view(-1, 1, 1)
    sigma = (2 * rad + 1).double() / 6
    gauss = torch.exp(-(dr**2 + dc**2).float() / (2 * sigma * sigma).float())
    gauss = gauss * ((dr.abs() <= rad) & (dc.abs() <= rad))
    index = classes.view(-1, 1).expand(-1, height * width)
    return heatmap.scatter_reduce(0, index, gauss.reshape(-1, height * width), reduce="amax").reshape(
        num_classes, height, width
    )


def draw_gaussian(heatmap: torch.Tensor, row: int, col: int, radius: int) -> None:
    """In place: ``heatmap (H, W) = max(heatmap, G)`` with ``G`` the Gaussian of :func:`draw_gaussians`
    of radius ``radius`` centred at cell ``(row, col)``."""
    index = torch.tensor([row], device=heatmap.device), torch.tensor([col], device=heatmap.device)
    g = draw_gaussians(*index, torch.tensor([radius], device=heatmap.device), torch.zeros_like(index[0]), 1, *heatmap.shape)
    torch.maximum(heatmap, g[0].to(heatmap.dtype), out=heatmap)
