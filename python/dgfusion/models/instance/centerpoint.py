"""The CenterPoint proposal head of IFG: heatmaps per task group, box regression, decoding.

One head runs on ``F_L`` and one on ``F_C'``. The paper says "the additional
prediction head does not use the GT annotations during training or inference",
yet its loss section applies a focal loss to that head (and ``L_L``, ``L_C`` are
"the instance prediction loss" of each branch). We read the first sentence as
"the proposals are never replaced by GT boxes" and train each head with
CenterPoint's own losses from GT targets: Gaussian focal loss on the heatmaps and
a weighted L1 loss on the regression maps at the GT centres.

Regression channels (CenterPoint order): ``reg (2)`` sub-cell offset of the
centre in (col, row), ``height (1)`` z of the box centre, ``dim (3)`` log of
``(dx, dy, dz)``, ``rot (2)`` ``(sin yaw, cos yaw)``, ``vel (2)`` ``(vx, vy)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dgfusion.conventions import CLASS_TO_LABEL, BevGrid
from dgfusion.models.instance.config import DGFusionConfig

REGRESSION_HEADS: tuple[tuple[str, int], ...] = (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))
HEATMAP_PRIOR_BIAS = -2.19  # CenterPoint's heatmap bias init, sigmoid = 0.1
LOG_DIM_LIMIT = 5.0  # keeps decoded sizes finite (exp(5) = 148 m) for untrained heads


@dataclass
class Proposals:
    """Proposals of one sample: ``boxes (N, 9)`` LiDAR frame, ``scores (N,)``, ``labels (N,)`` int64."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def select(self, keep: torch.Tensor) -> "Proposals":
        return Proposals(self.boxes[keep], self.scores[keep], self.labels[keep])


@dataclass
class TaskTargets:
    """CenterPoint targets of one task over a batch.

    ``heatmap (B, n_cls, H, W)``; per GT object inside the map: ``batch (M,)``,
    ``rows (M,)``, ``cols (M,)`` its integer centre cell, ``classes (M,)`` index
    within the task, ``boxes (M, 10)`` the regression target.
    """

    heatmap: torch.Tensor
    batch: torch.Tensor
    rows: torch.Tensor
    cols: torch.Tensor
    classes: torch.Tensor
    boxes: torch.Tensor


def gaussian_radius(height: torch.Tensor, width: torch.Tensor, min_overlap: float) -> torch.Tensor:
    """CenterPoint's (CornerNet's) radius rule for box sizes in cells; ``(M,)`` -> ``(M,)``.

    The smallest of the three radii at which a shifted box keeps IoU >= ``min_overlap``,
    with CenterPoint's exact formulas (``(b + sqrt(b^2 - 4ac)) / 2``).
    """
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + torch.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_gaussians(
    rows: torch.Tensor, cols: torch.Tensor, radius: torch.Tensor, classes: torch.Tensor, num_classes: int, height: int, width: int
) -> torch.Tensor:
    """Max of CenterPoint's truncated Gaussians, one per object -> ``(num_classes, H, W)``.

    Object ``m`` puts ``exp(-(dr^2 + dc^2) / (2 sigma^2))``, ``sigma = (2 r + 1) / 6``,
    on the cells within ``|dr|, |dc| <= r`` of its integer centre ``(rows[m], cols[m])``.
    """
    heatmap = torch.zeros((num_classes, height * width), device=rows.device)
    if rows.numel() == 0:
        return heatmap.reshape(num_classes, height, width)
    r = torch.arange(height, device=rows.device).view(1, height, 1)
    c = torch.arange(width, device=rows.device).view(1, 1, width)
    dr = r - rows.view(-1, 1, 1)
    dc = c - cols.view(-1, 1, 1)
    rad = radius.view(-1, 1, 1)
    sigma = (2 * rad + 1).float() / 6
    gauss = torch.exp(-(dr**2 + dc**2).float() / (2 * sigma**2))
    gauss = gauss * ((dr.abs() <= rad) & (dc.abs() <= rad))
    index = classes.view(-1, 1).expand(-1, height * width)
    return heatmap.scatter_reduce(0, index, gauss.reshape(-1, height * width), reduce="amax").reshape(
        num_classes, height, width
    )


def _conv_bn_relu(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True)
    )


class _TaskHead(nn.Module):
    """CenterPoint's SepHead: per output, ``convs - 1`` conv-BN-ReLU layers and a final 3x3 conv.

    With ``convs == 1`` every output is a single 3x3 conv of the same input, so they
    are one conv with the outputs' channels stacked (the same function and the same
    default init, one kernel call instead of six).
    """

    def __init__(self, channels: int, num_classes: int, convs: int) -> None:
        super().__init__()
        self.outputs = (("heatmap", num_classes),) + REGRESSION_HEADS
        if convs == 1:
            self.merged = nn.Conv2d(channels, sum(n for _, n in self.outputs), 3, padding=1)
            with torch.no_grad():
                self.merged.bias[:num_classes] = HEATMAP_PRIOR_BIAS
            return
        self.merged = None
        self.branches = nn.ModuleDict()
        for name, out_channels in self.outputs:
            layers = [_conv_bn_relu(channels, channels) for _ in range(convs - 1)]
            final = nn.Conv2d(channels, out_channels, 3, padding=1)
            if name == "heatmap":
                nn.init.constant_(final.bias, HEATMAP_PRIOR_BIAS)
            self.branches[name] = nn.Sequential(*layers, final)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.merged is not None:
            parts = self.merged(x).split([n for _, n in self.outputs], dim=1)
            return {name: part for (name, _), part in zip(self.outputs, parts)}
        return {name: branch(x) for name, branch in self.branches.items()}


class CenterPointHead(nn.Module):
    """Proposal head on one BEV map ``(B, C_in, H, W)``, CenterPoint's nuScenes settings.

    ``forward`` returns one dict per task group with ``heatmap (B, n_cls, H, W)``
    logits and the regression maps of :data:`REGRESSION_HEADS`.
    """

    def __init__(self, in_channels: int, cfg: DGFusionConfig, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.task_labels = [[CLASS_TO_LABEL[name] for name in task] for task in cfg.proposal_tasks]
        self.top_k = cfg.proposals_per_task
        self.nms_kernel = cfg.proposal_nms_kernel
        self.gaussian_overlap = cfg.gaussian_overlap
        self.min_radius = cfg.min_radius
        self.regression_weight = cfg.regression_weight
        self.register_buffer("code_weights", torch.tensor(cfg.code_weights, dtype=torch.float32), persistent=False)
        self.shared = _conv_bn_relu(in_channels, cfg.proposal_channels)
        self.tasks = nn.ModuleList(
            _TaskHead(cfg.proposal_channels, len(labels), cfg.proposal_head_convs) for labels in self.task_labels
        )

    def forward(self, bev: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        x = self.shared(bev)
        return [task(x) for task in self.tasks]

    # ----------------------------------------------------------------- targets

    def targets(self, gt_boxes: list[torch.Tensor], gt_labels: list[torch.Tensor], height: int, width: int) -> list[TaskTargets]:
        """CenterPoint targets per task for a batch of GT ``boxes (K, 9)`` and ``labels (K,)``.

        Objects whose centre lies outside the map or whose label is in no task
        (``-1``) get no target.
        """
        device = self.code_weights.device
        per_task: list[list[tuple]] = [[] for _ in self.task_labels]
        for b, (boxes, labels) in enumerate(zip(gt_boxes, gt_labels)):
            boxes = boxes.to(device=device, dtype=torch.float32)
            labels = labels.to(device)
            rc = self.grid.to_cell(boxes[:, :2])
            rows_f, cols_f = rc[:, 0], rc[:, 1]
            rows, cols = rows_f.floor().long(), cols_f.floor().long()
            inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
            for t, task in enumerate(self.task_labels):
                task_tensor = torch.tensor(task, device=device)
                match = labels.view(-1, 1) == task_tensor.view(1, -1)  # (K, n_cls)
                keep = inside & match.any(dim=1)
                classes = match[keep].float().argmax(dim=1)
                kb = boxes[keep]
                regression = torch.cat(
                    (
                        (cols_f[keep] - cols[keep]).unsqueeze(1),
                        (rows_f[keep] - rows[keep]).unsqueeze(1),
                        kb[:, 2:3],
                        kb[:, 3:6].clamp_min(1e-3).log(),
                        torch.sin(kb[:, 6:7]),
                        torch.cos(kb[:, 6:7]),
                        torch.nan_to_num(kb[:, 7:9]),  # nuScenes has boxes without a velocity (NaN)
                    ),
                    dim=1,
                )
                radius = gaussian_radius(kb[:, 4] / self.grid.cell, kb[:, 3] / self.grid.cell, self.gaussian_overlap)
                radius = radius.floor().long().clamp_min(self.min_radius)
                heatmap = draw_gaussians(rows[keep], cols[keep], radius, classes, len(task), height, width)
                per_task[t].append((heatmap, torch.full_like(classes, b), rows[keep], cols[keep], classes, regression))
        return [
            TaskTargets(
                heatmap=torch.stack([p[0] for p in parts]),
                batch=torch.cat([p[1] for p in parts]),
                rows=torch.cat([p[2] for p in parts]),
                cols=torch.cat([p[3] for p in parts]),
                classes=torch.cat([p[4] for p in parts]),
                boxes=torch.cat([p[5] for p in parts]),
            )
            for parts in per_task
        ]

    # ------------------------------------------------------------------- loss

    def loss(self, preds: list[dict[str, torch.Tensor]], gt_boxes: list[torch.Tensor], gt_labels: list[torch.Tensor]) -> torch.Tensor:
        """Sum over tasks of ``focal(heatmap) + regression_weight * L1(code-weighted boxes)``."""
        height, width = preds[0]["heatmap"].shape[-2:]
        total = preds[0]["heatmap"].new_zeros(())
        for pred, target in zip(preds, self.targets(gt_boxes, gt_labels, height, width)):
            total = total + gaussian_focal_loss(pred["heatmap"], target)
            regression = torch.cat([pred[name] for name, _ in REGRESSION_HEADS], dim=1)  # (B, 10, H, W)
            at_centres = regression[target.batch, :, target.rows, target.cols]  # (M, 10)
            l1 = (at_centres.float() - target.boxes).abs() * self.code_weights
            total = total + self.regression_weight * l1.sum() / (target.boxes.shape[0] + 1e-4)
        return total

    # ----------------------------------------------------------------- decode

    @torch.no_grad()
    def decode(self, preds: list[dict[str, torch.Tensor]], score_threshold: float) -> list[Proposals]:
        """Top-k per task of the max-pool-NMSed sigmoid heatmaps; scores below the threshold dropped.

        Returns one :class:`Proposals` per sample; boxes are 9-dim, detached.
        """
        batch = preds[0]["heatmap"].shape[0]
        parts: list[list[Proposals]] = [[] for _ in range(batch)]
        for pred, labels in zip(preds, self.task_labels):
            heat = pred["heatmap"].float().sigmoid()
            b, n_cls, h, w = heat.shape
            peaks = F.max_pool2d(heat, self.nms_kernel, stride=1, padding=self.nms_kernel // 2)
            heat = heat * (heat == peaks)
            scores, index = heat.reshape(b, -1).topk(min(self.top_k, n_cls * h * w), dim=1)
            classes, pixel = index // (h * w), index % (h * w)
            rows, cols = pixel // w, pixel % w

            def gather(name: str) -> torch.Tensor:
                m = pred[name].float()
                return m.reshape(b, m.shape[1], h * w).gather(2, pixel.unsqueeze(1).expand(-1, m.shape[1], -1)).transpose(1, 2)

            reg, z, dim, rot, vel = (gather(name) for name, _ in REGRESSION_HEADS)
            rc = torch.stack((rows + reg[..., 1], cols + reg[..., 0]), dim=-1)
            xy = self.grid.to_metric(rc)
            yaw = torch.atan2(rot[..., 0], rot[..., 1]).unsqueeze(-1)
            boxes = torch.cat((xy, z, dim.clamp(-LOG_DIM_LIMIT, LOG_DIM_LIMIT).exp(), yaw, vel), dim=-1)
            task_labels = torch.tensor(labels, device=heat.device)[classes]
            for i in range(b):
                keep = scores[i] >= score_threshold
                parts[i].append(Proposals(boxes[i][keep], scores[i][keep], task_labels[i][keep]))
        return [
            Proposals(
                torch.cat([p.boxes for p in sample]), torch.cat([p.scores for p in sample]), torch.cat([p.labels for p in sample])
            )
            for sample in parts
        ]


def gaussian_focal_loss(logits: torch.Tensor, target: TaskTargets) -> torch.Tensor:
    """CenterPoint's FastFocalLoss (alpha 2, beta 4), normalised by the number of objects.

    ``logits (B, n_cls, H, W)``; positives at each object's centre cell and class.
    """
    pred = logits.float().sigmoid().clamp(1e-4, 1 - 1e-4)
    negative = (torch.log(1 - pred) * pred**2 * (1 - target.heatmap) ** 4).sum()
    num_pos = target.batch.shape[0]
    if num_pos == 0:
        return -negative
    pos_pred = pred[target.batch, target.classes, target.rows, target.cols]
    positive = (torch.log(pos_pred) * (1 - pos_pred) ** 2).sum()
    return -(positive + negative) / num_pos

