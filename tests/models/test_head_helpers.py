"""The heads' shared targets, focal losses and peaks give the values each head computed with its own copy.

Each ``*_before`` function is the code a head had before the copies were merged
(issue 14), kept here as the reference: TransFusion's per-object loop with its
float64 radius and in-place Gaussians, CenterPoint's Gaussians and FastFocalLoss, both max-pool
NMS variants.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from dgfusion.conventions import BevGrid
from dgfusion.models.config import HeadConfig
from dgfusion.models.dgfusion.config import DGFusionConfig
from dgfusion.models.heads.centerpoint import CenterPointHead, heatmap_focal_loss
from dgfusion.models.heads.losses import gaussian_focal_loss
from dgfusion.models.heads.peaks import dense_class_peaks, local_maxima
from dgfusion.models.heads.targets import draw_gaussians, gaussian_radius
from dgfusion.models.heads.transfusion import TransFusionHead

GRID = BevGrid(-12.8, -12.8, 12.8, 12.8, 0.8)  # 32 x 32


def radius_before(height: float, width: float, overlap: float) -> float:
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - overlap) / (1 + overlap)
    r1 = (b1 + math.sqrt(max(b1 * b1 - 4 * a1 * c1, 0.0))) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - overlap) * width * height
    r2 = (b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / 2
    a3, b3 = 4 * overlap, -2 * overlap * (height + width)
    c3 = (overlap - 1) * width * height
    r3 = (b3 + math.sqrt(max(b3 * b3 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def transfusion_heatmap_before(boxes: torch.Tensor, labels: torch.Tensor, cfg: HeadConfig) -> torch.Tensor:
    heatmap = boxes.new_zeros(10, GRID.height, GRID.width)
    cells = GRID.to_cell(boxes[:, :2]).floor().long().tolist()
    for (row, col), box, label in zip(cells, boxes.tolist(), labels.tolist()):
        width, length = box[3] / GRID.cell, box[4] / GRID.cell
        if width <= 0 or length <= 0 or not (0 <= row < GRID.height and 0 <= col < GRID.width):
            continue
        radius = max(cfg.min_radius, int(radius_before(length, width, cfg.gaussian_overlap)))
        sigma = (2 * radius + 1) / 6
        r = torch.arange(-radius, radius + 1, dtype=heatmap.dtype)
        g = torch.exp(-(r.view(-1, 1) ** 2 + r.view(1, -1) ** 2) / (2 * sigma * sigma))
        top, bottom = min(row, radius), min(GRID.height - row, radius + 1)
        left, right = min(col, radius), min(GRID.width - col, radius + 1)
        region = heatmap[label, row - top : row + bottom, col - left : col + right]
        torch.maximum(region, g[radius - top : radius + bottom, radius - left : radius + right], out=region)
    return heatmap


def centerpoint_focal_before(logits: torch.Tensor, target) -> torch.Tensor:
    pred = logits.float().sigmoid().clamp(1e-4, 1 - 1e-4)
    negative = (torch.log(1 - pred) * pred**2 * (1 - target.heatmap) ** 4).sum()
    if target.batch.shape[0] == 0:
        return -negative
    pos_pred = pred[target.batch, target.classes, target.rows, target.cols]
    positive = (torch.log(pos_pred) * (1 - pos_pred) ** 2).sum()
    return -(positive + negative) / target.batch.shape[0]


def random_boxes(n: int, gen: torch.Generator, extent: float, size: float) -> torch.Tensor:
    return torch.cat(
        [torch.rand(n, 2, generator=gen) * 2 * extent - extent, torch.rand(n, 1, generator=gen),
         torch.rand(n, 3, generator=gen) * size + 0.05, torch.rand(n, 3, generator=gen)], dim=1,
    )  # fmt: skip


def test_gaussian_radius_of_floats_and_tensors_is_centerpoint_formula():
    gen = torch.Generator().manual_seed(0)
    sizes = torch.rand(2, 2000, generator=gen, dtype=torch.float64) * 60
    want = torch.tensor([radius_before(h, w, 0.1) for h, w in sizes.T.tolist()], dtype=torch.float64)
    got = gaussian_radius(sizes[0], sizes[1], 0.1)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, want, rtol=1e-15, atol=0)  # torch's sqrt may round 1 ulp apart from math's
    assert torch.equal(got.floor(), want.floor())
    assert math.isclose(gaussian_radius(7.5, 3.25, 0.1), radius_before(7.5, 3.25, 0.1), rel_tol=1e-15)


def test_transfusion_heatmap_targets_equal_the_per_object_loop():
    cfg = HeadConfig(num_proposals=20, hidden_channels=16, num_heads=2, ffn_channels=16, head_conv=8)
    head = TransFusionHead(8, cfg, GRID, (-12.8, -12.8, -5.0, 12.8, 12.8, 3.0))
    gen = torch.Generator().manual_seed(1)
    boxes = random_boxes(60, gen, extent=15.0, size=12.0)  # some centres off the map
    boxes[3, 3] = 0.0  # no width: no Gaussian
    labels = torch.randint(0, 10, (60,), generator=gen)
    assert torch.equal(head.heatmap_targets(boxes, labels), transfusion_heatmap_before(boxes, labels, cfg))
    empty = head.heatmap_targets(boxes[:0], labels[:0])
    assert empty.shape == (10, 32, 32) and not empty.any()


def centerpoint_gaussians_before(rows, cols, radius, classes, num_classes: int, height: int, width: int) -> torch.Tensor:
    heatmap = torch.zeros((num_classes, height, width))
    for row, col, rad, cls in zip(*(t.tolist() for t in (rows, cols, radius, classes))):
        dr, dc = torch.arange(height).view(-1, 1) - row, torch.arange(width).view(1, -1) - col
        sigma = torch.tensor(2 * rad + 1).float() / 6
        g = torch.exp(-(dr**2 + dc**2).float() / (2 * sigma**2)) * ((dr.abs() <= rad) & (dc.abs() <= rad))
        heatmap[cls] = torch.maximum(heatmap[cls], g)
    return heatmap


def test_gaussians_within_float32_rounding_of_centerpoint_drawing():
    """CenterPoint rounded ``sigma`` and ``2 sigma^2`` to float32 separately, TransFusion (kept) once:
    the values differ by a few float32 ulps (the exponent's one, times its size), the peaks not at all."""
    gen = torch.Generator().manual_seed(2)
    rows, cols = torch.randint(-3, 43, (40,), generator=gen), torch.randint(-3, 33, (40,), generator=gen)
    radius, classes = torch.randint(0, 30, (40,), generator=gen), torch.randint(0, 3, (40,), generator=gen)
    got = draw_gaussians(rows, cols, radius, classes, 3, 40, 30)
    want = centerpoint_gaussians_before(rows, cols, radius, classes, 3, 40, 30)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=0)  # exp makes 1 ulp of its argument |argument| <= 4.5 ulps
    assert torch.equal(got.eq(1), want.eq(1)) and torch.equal(got > 0, want > 0)


def test_centerpoint_focal_loss_is_its_fast_focal_loss():
    cfg = DGFusionConfig(proposal_channels=8, proposals_per_task=4)
    head = CenterPointHead(5, cfg, BevGrid(-5.0, -5.0, 5.0, 5.0, 0.5))  # 20 x 20
    gen = torch.Generator().manual_seed(2)
    gt = [random_boxes(k, gen, extent=6.0, size=6.0) for k in (15, 9)]
    labels = [torch.randint(-1, 10, (k,), generator=gen) for k in (15, 9)]
    gt[0][1, :2], labels[0][1] = gt[0][0, :2], labels[0][0]  # two objects in one cell count twice
    preds = head(torch.randn(2, 5, 20, 20, generator=gen))
    targets = head.targets(gt, labels, 20, 20)
    assert any(t.batch.numel() == 0 for t in targets) and any(t.batch.numel() > 1 for t in targets)
    for pred, target in zip(preds, targets):
        assert torch.equal(heatmap_focal_loss(pred["heatmap"], target), centerpoint_focal_before(pred["heatmap"], target))


def test_gaussian_focal_loss_is_the_transfusion_formula():
    gen = torch.Generator().manual_seed(3)
    pred = torch.rand(2, 10, 16, 16, generator=gen).clamp(1e-4, 1 - 1e-4)
    target = torch.rand(2, 10, 16, 16, generator=gen)
    target[target > 0.9] = 1.0
    eps, pos = 1e-12, target.eq(1).float()
    want = -(pred + eps).log() * (1 - pred).pow(2.0) * pos - (1 - pred + eps).log() * pred.pow(2.0) * (1 - target).pow(4.0) * (1 - pos)
    assert torch.equal(gaussian_focal_loss(pred, target), want)


def test_peaks_equal_both_max_pool_versions():
    gen = torch.Generator().manual_seed(4)
    heat = torch.randint(0, 5, (2, 10, 9, 11), generator=gen).float() / 5  # many ties
    for kernel in (1, 3, 5):
        for border in (False, True):
            keep = heat == F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
            if border and kernel > 1:
                inner = torch.zeros_like(keep)
                inner[..., kernel // 2 : 9 - kernel // 2, kernel // 2 : 11 - kernel // 2] = True
                keep &= inner
            keep[:, [8, 9]] = True
            want = heat * keep if kernel > 1 else heat
            assert torch.equal(local_maxima(heat, kernel, (8, 9), border), want)
        logits = torch.randn(2, 4, 9, 11, generator=gen)
        scores = logits.sigmoid()
        scores = scores * (scores == F.max_pool2d(scores, kernel, stride=1, padding=kernel // 2))
        want = scores.reshape(2, 4, -1).topk(7, dim=2)
        got = dense_class_peaks(logits, kernel, 7)
        assert torch.equal(got.values, want.values) and torch.equal(got.indices, want.indices)
