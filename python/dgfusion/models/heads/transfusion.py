"""TransFusion head (Bai et al. 2022), as used by BEVFusion, with one decoder layer.

Queries: the class heatmap of the BEV map, local maxima kept by a max-pool NMS,
top-``num_proposals`` (class, cell) pairs; each query is the BEV feature at its
cell plus an embedding of its class. One transformer decoder layer (self-attention
among queries, cross-attention to the BEV map, learned positional encodings of
the BEV cell positions) and FFN branches predict, per query, the centre (cell
units, as an offset added to the query cell centre), height z, log size, heading
(sin, cos), velocity and class logits.

Box code (10 values, the order of ``HeadConfig.code_weights``): centre column and
row as continuous :class:`BevGrid` cells ``(x_cell, y_cell)``, z (box centre), log
``(dx, dy, dz)``, ``sin yaw``, ``cos yaw``, ``vx``, ``vy``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dgfusion.conventions import NUM_CLASSES, BevGrid
from dgfusion.models.config import HeadConfig
from dgfusion.models.heads.assigner import hungarian_assign
from dgfusion.models.heads.losses import clamp_sigmoid, gaussian_focal_loss, sigmoid_focal_loss
from dgfusion.models.heads.peaks import local_maxima
from dgfusion.models.heads.targets import draw_gaussians, gaussian_radius
from dgfusion.structures import Detections

# Prediction branches and their widths; their concatenation (without heatmap) is the box code.
BRANCHES: tuple[tuple[str, int], ...] = (("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))
PRIOR_BIAS = -2.19  # sigmoid^-1(0.1): heatmap and class-logit bias init (CenterNet)


def encode_boxes(boxes: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """LiDAR boxes ``(G, 9)`` -> box codes ``(G, 10)`` (see the module docstring)."""
    rc = grid.to_cell(boxes[:, :2])
    return torch.cat(
        (
            rc[:, [1, 0]],
            boxes[:, 2:3],
            boxes[:, 3:6].clamp(min=1e-3).log(),
            boxes[:, 6:7].sin(),
            boxes[:, 6:7].cos(),
            torch.nan_to_num(boxes[:, 7:9]),
        ),
        dim=1,
    )


def decode_boxes(codes: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Box codes ``(..., 10)`` -> LiDAR boxes ``(..., 9)``; inverse of :func:`encode_boxes`.

    Log sizes are clamped to [-10, 10] so an untrained head never emits infinite boxes.
    """
    xy = grid.to_metric(codes[..., [1, 0]])
    yaw = torch.atan2(codes[..., 6:7], codes[..., 7:8])
    return torch.cat((xy, codes[..., 2:3], codes[..., 3:6].clamp(-10.0, 10.0).exp(), yaw, codes[..., 8:10]), dim=-1)


def bev_positions(grid: BevGrid) -> torch.Tensor:
    """Cell centres ``(H * W, 2)`` as ``(x_cell, y_cell)``, row-major like a flattened ``(H, W)`` map."""
    rows, cols = torch.meshgrid(torch.arange(grid.height), torch.arange(grid.width), indexing="ij")
    return torch.stack((cols, rows), dim=-1).reshape(-1, 2).float() + 0.5


class PositionEmbeddingLearned(nn.Module):
    """``(B, L, 2)`` positions -> ``(B, L, C)`` (two 1x1 convs with BN/ReLU, as TransFusion)."""

    def __init__(self, channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv1d(2, channels, 1), nn.BatchNorm1d(channels), nn.ReLU(inplace=True), nn.Conv1d(channels, channels, 1))

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        return self.net(pos.transpose(1, 2)).transpose(1, 2)


class DecoderLayer(nn.Module):
    """Post-norm transformer decoder layer: self-attention, cross-attention to the BEV map, FFN."""

    def __init__(self, channels: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn, channels))
        self.norms = nn.ModuleList(nn.LayerNorm(channels) for _ in range(3))
        self.dropouts = nn.ModuleList(nn.Dropout(dropout) for _ in range(3))
        self.query_pos = PositionEmbeddingLearned(channels)
        self.key_pos = PositionEmbeddingLearned(channels)

    def forward(self, query: torch.Tensor, key: torch.Tensor, query_pos: torch.Tensor, key_pos: torch.Tensor) -> torch.Tensor:
        """``query (B, P, C)``, ``key (B, L, C)``, positions ``(B, P, 2)`` / ``(B, L, 2)`` -> ``(B, P, C)``."""
        qpe, kpe = self.query_pos(query_pos), self.key_pos(key_pos)
        q = query + qpe
        query = self.norms[0](query + self.dropouts[0](self.self_attn(q, q, q, need_weights=False)[0]))
        k = key + kpe
        query = self.norms[1](query + self.dropouts[1](self.cross_attn(query + qpe, k, k, need_weights=False)[0]))
        return self.norms[2](query + self.dropouts[2](self.ffn(query)))


def _branch(cin: int, hidden: int, cout: int, bias: float | None = None) -> nn.Sequential:
    out = nn.Conv1d(hidden, cout, 1)
    if bias is not None:
        nn.init.constant_(out.bias, bias)
    return nn.Sequential(nn.Conv1d(cin, hidden, 1, bias=False), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), out)


class TransFusionHead(nn.Module):
    """BEV map ``(B, C_in, H, W)`` on ``grid`` -> query predictions; :meth:`loss` and :meth:`decode` consume them."""

    def __init__(self, in_channels: int, cfg: HeadConfig, grid: BevGrid, point_cloud_range, num_classes: int = NUM_CLASSES):
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.num_classes = num_classes
        c = cfg.hidden_channels
        self.shared_conv = nn.Conv2d(in_channels, c, 3, padding=1)
        self.heatmap_head = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True), nn.Conv2d(c, num_classes, 3, padding=1)
        )
        nn.init.constant_(self.heatmap_head[-1].bias, PRIOR_BIAS)
        self.class_encoding = nn.Conv1d(num_classes, c, 1)
        self.decoder = DecoderLayer(c, cfg.num_heads, cfg.ffn_channels, cfg.dropout)
        self.branches = nn.ModuleDict({name: _branch(c, cfg.head_conv, width) for name, width in BRANCHES})
        self.branches["heatmap"] = _branch(c, cfg.head_conv, num_classes, PRIOR_BIAS)
        self.register_buffer("bev_pos", bev_positions(grid), persistent=False)
        self.register_buffer("code_weights", torch.tensor(cfg.code_weights, dtype=torch.float32), persistent=False)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Returns ``dense_heatmap (B, K, H, W)`` logits, ``query_labels (B, P)``, ``query_index (B, P)``
        (flat cell), ``query_heatmap_score (B, K, P)``, ``code (B, P, 10)`` and ``cls_logits (B, P, K)``."""
        b, _, h, w = x.shape
        if (h, w) != (self.grid.height, self.grid.width):
            raise ValueError(f"TransFusionHead: BEV map {h}x{w} does not match the grid {self.grid.height}x{self.grid.width}")
        feat = self.shared_conv(x)
        flat = feat.flatten(2)  # (B, C, HW)
        dense = self.heatmap_head(feat)
        with torch.no_grad():
            heat = local_maxima(dense.sigmoid(), self.cfg.nms_kernel_size, self.cfg.nms_exempt_labels, self.cfg.nms_suppress_border)
            # argsort, as OpenPCDet: on one device, tied scores (flat background) pick the same cells as there.
            top = heat.flatten(1).argsort(dim=1, descending=True)[:, : self.cfg.num_proposals]  # over (K, HW)
            labels = torch.div(top, h * w, rounding_mode="floor")
            index = top % (h * w)
        query = flat.gather(2, index.unsqueeze(1).expand(-1, flat.shape[1], -1))
        query = query + self.class_encoding(F.one_hot(labels, self.num_classes).transpose(1, 2).to(query.dtype))
        pos = self.bev_pos.to(x.dtype)
        query_pos = pos[index]  # (B, P, 2)
        key_pos = pos.unsqueeze(0).expand(b, -1, -1)
        out = self.decoder(query.transpose(1, 2), flat.transpose(1, 2), query_pos, key_pos).transpose(1, 2)  # (B, C, P)
        preds = {name: self.branches[name](out) for name, _ in BRANCHES}
        preds["center"] = preds["center"] + query_pos.transpose(1, 2)
        code = torch.cat([preds[name] for name, _ in BRANCHES], dim=1).transpose(1, 2)  # (B, P, 10)
        # The scores of the max-pool-suppressed heatmap, as TransFusion (0 for a suppressed class of a query).
        score = heat.flatten(2).gather(2, index.unsqueeze(1).expand(-1, self.num_classes, -1))
        return {
            "dense_heatmap": dense,
            "query_labels": labels,
            "query_index": index,
            "query_heatmap_score": score,
            "code": code,
            "cls_logits": self.branches["heatmap"](out).transpose(1, 2),
        }

    def heatmap_targets(self, gt_boxes: torch.Tensor, gt_labels: torch.Tensor) -> torch.Tensor:
        """Gaussian class heatmap ``(K, H, W)`` with value 1 at the cell holding each GT centre (CenterPoint radius).

        Boxes with a non-positive (or NaN) size or a centre outside the map get no Gaussian;
        the radius is computed in float64 from the sizes in cells.
        """
        grid = self.grid
        rows, cols = grid.to_cell(gt_boxes[:, :2]).floor().long().unbind(1)
        sizes = gt_boxes[:, 3:5].double() / grid.cell  # (dx, dy) in cells
        keep = (sizes > 0).all(dim=1) & (rows >= 0) & (rows < grid.height) & (cols >= 0) & (cols < grid.width)
        radius = gaussian_radius(sizes[keep, 1], sizes[keep, 0], self.cfg.gaussian_overlap).long().clamp_min(self.cfg.min_radius)
        return draw_gaussians(rows[keep], cols[keep], radius, gt_labels[keep], self.num_classes, grid.height, grid.width).to(gt_boxes.dtype)

    def loss(self, preds: dict[str, torch.Tensor], gt_boxes: list[torch.Tensor], gt_labels: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """Weighted ``loss_cls`` (focal), ``loss_bbox`` (L1 on codes), ``loss_heatmap`` (Gaussian focal).

        GT with label -1 is ignored; samples without GT give pure background targets.
        """
        cfg = self.cfg
        code, logits = preds["code"].float(), preds["cls_logits"].float()  # losses in float32 under AMP
        b, p, k = logits.shape
        cls_targets = logits.new_zeros(b, p, k)
        box_targets = code.new_zeros(b, p, code.shape[-1])
        box_weights = code.new_zeros(b, p, code.shape[-1])
        heat_targets = []
        with torch.no_grad():
            pred_boxes = decode_boxes(code.detach(), self.grid)
            query_heat = preds["query_heatmap_score"].float().gather(1, preds["query_labels"].unsqueeze(1)).squeeze(1)  # (B, P)
        for i in range(b):
            keep = gt_labels[i] >= 0
            boxes, labels = gt_boxes[i][keep].to(code.dtype), gt_labels[i][keep].long()
            heat_targets.append(self.heatmap_targets(boxes, labels))
            assigned, _ = hungarian_assign(
                logits[i].detach(), pred_boxes[i], boxes, labels, self.point_cloud_range,
                cfg.cls_cost_weight, cfg.reg_cost_weight, cfg.iou_cost_weight, cfg.focal_alpha, cfg.focal_gamma,
                preds["query_labels"][i], query_heat[i], cfg.heatmap_cost_weight,
            )  # fmt: skip
            pos = assigned >= 0
            if pos.any():
                gt_idx = assigned[pos]
                cls_targets[i, pos, labels[gt_idx]] = 1.0
                box_targets[i, pos] = encode_boxes(boxes[gt_idx], self.grid)
                box_weights[i, pos] = self.code_weights.to(code.dtype)
        num_pos = max(float((box_weights[..., 0] > 0).sum()), 1.0)
        loss_cls = sigmoid_focal_loss(logits, cls_targets, cfg.focal_alpha, cfg.focal_gamma).sum() / num_pos
        loss_bbox = ((code - box_targets).abs() * box_weights).sum() / num_pos
        heat_target = torch.stack(heat_targets)
        num_peaks = max(float(heat_target.eq(1).sum()), 1.0)
        loss_heatmap = gaussian_focal_loss(clamp_sigmoid(preds["dense_heatmap"].float()), heat_target).sum() / num_peaks
        return {
            "loss_cls": cfg.loss_cls_weight * loss_cls,
            "loss_bbox": cfg.loss_bbox_weight * loss_bbox,
            "loss_heatmap": cfg.loss_heatmap_weight * loss_heatmap,
        }

    @torch.no_grad()
    def decode(self, preds: dict[str, torch.Tensor]) -> list[Detections]:
        """Per sample: score = sigmoid(class logit) x heatmap score of the query, on the query's class;
        boxes with score > ``score_threshold`` and centre inside ``post_center_range`` are kept."""
        cfg = self.cfg
        probs = preds["cls_logits"].float().sigmoid() * preds["query_heatmap_score"].float().transpose(1, 2)
        one_hot = F.one_hot(preds["query_labels"], self.num_classes).to(probs.dtype)
        scores, labels = (probs * one_hot).max(dim=-1)
        boxes = decode_boxes(preds["code"].float(), self.grid)
        lo = boxes.new_tensor(cfg.post_center_range[:3])
        hi = boxes.new_tensor(cfg.post_center_range[3:])
        out = []
        for i in range(boxes.shape[0]):
            keep = (scores[i] > cfg.score_threshold) & ((boxes[i, :, :3] >= lo) & (boxes[i, :, :3] <= hi)).all(dim=-1)
            order = scores[i][keep].argsort(descending=True)
            out.append(Detections(boxes[i][keep][order].float(), scores[i][keep][order].float(), labels[i][keep][order]))
        return out
