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

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dgfusion import ops
from dgfusion.conventions import CLASS_TO_LABEL, BevGrid
from dgfusion.models.dgfusion.config import DGFusionConfig
from dgfusion.models.heads.layout import conv2d
from dgfusion.models.heads.losses import clamp_sigmoid, gaussian_focal_negative, gaussian_focal_positive
from dgfusion.models.heads.peaks import dense_class_peaks
from dgfusion.models.heads.targets import draw_gaussians, gaussian_radius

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


def _conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class _TaskHead(nn.Module):
    """CenterPoint's SepHead: per output, ``convs - 1`` conv-BN-ReLU layers and a final 3x3 conv.

    With ``convs == 1`` every output is a single 3x3 conv of the same input, so they
    are one conv with the outputs' channels stacked (the same function and the same
    default init, one kernel call instead of six).
    """

    def __init__(self, channels: int, num_classes: int, convs: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.convs = convs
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
            return self.split(self.merged(x))
        return {name: branch(x) for name, branch in self.branches.items()}

    def split(self, merged: torch.Tensor) -> dict[str, torch.Tensor]:
        """The stacked outputs ``(B, n_cls + 10, H, W)`` of the merged conv as named maps."""
        parts = merged.split([n for _, n in self.outputs], dim=1)
        return {name: part for (name, _), part in zip(self.outputs, parts)}

    def regression_layers(self) -> list[_Layer]:
        """The regression branches as a plan of convs, one per layer, all five branches in it.

        ``convs == 1``: the regression rows of the merged conv. Otherwise the first
        layer stacks the branches' weights, the inner layers are grouped by branch,
        the final layer is block-diagonal (each branch reads its own channels), and
        each conv-BN-ReLU layer carries its BatchNorm's running statistics.
        """
        if self.merged is not None:
            return [_Layer(self.merged.weight[self.num_classes :], self.merged.bias[self.num_classes :], 1, None)]
        branches = [self.branches[name] for name, _ in REGRESSION_HEADS]
        layers = []
        for layer in range(self.convs - 1):
            convs, norms = [branch[layer][0] for branch in branches], [branch[layer][1] for branch in branches]
            stats = tuple(torch.cat([getattr(n, key) for n in norms]) for key in ("running_mean", "running_var", "weight", "bias"))
            weight = torch.cat([c.weight for c in convs])
            layers.append(_Layer(weight, None, 1 if layer == 0 else len(branches), stats + (norms[0].eps,)))
        finals = [branch[-1] for branch in branches]
        channels = len(finals) * finals[0].in_channels
        weight = torch.block_diag(*[f.weight.flatten(1) for f in finals]).view(-1, channels, 3, 3)
        layers.append(_Layer(weight, torch.cat([f.bias for f in finals]), 1, None))
        return layers


@dataclass
class _Layer:
    """One valid 3x3 conv of a regression plan; ``norm`` = (mean, var, weight, bias, eps) of an
    eval-mode BatchNorm followed by ReLU, or None for the final conv."""

    weight: torch.Tensor
    bias: torch.Tensor | None
    groups: int
    norm: tuple | None


class CenterPointHead(nn.Module):
    """Proposal head on one BEV map ``(B, C_in, H, W)``, CenterPoint's nuScenes settings.

    ``forward`` returns one dict per task group with ``heatmap (B, n_cls, H, W)``
    logits and the regression maps of :data:`REGRESSION_HEADS`. With
    ``dense_regression=False`` (evaluation: only the peaks' boxes are needed) each
    dict holds the heatmap and ``shared``, the shared conv's map ``(B, C, H, W)``,
    and :meth:`decode` evaluates the regression branches at the top-k cells only.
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
        self.convs = cfg.proposal_head_convs
        self.register_buffer("code_weights", torch.tensor(cfg.code_weights, dtype=torch.float32), persistent=False)
        # Decoding runs all tasks at once on a (task, class slot) layout padded to the
        # largest task: ``task_channels`` indexes the concatenated heatmap channels (the
        # index ``sum(sizes)`` past the last one marks a padded slot), ``task_label_table``
        # gives the labels (-1 for padded slots).
        sizes = [len(labels) for labels in self.task_labels]
        slots = max(sizes)
        offsets = [sum(sizes[:t]) for t in range(len(sizes))]
        channels = [[offsets[t] + j if j < n else sum(sizes) for j in range(slots)] for t, n in enumerate(sizes)]
        table = [labels + [-1] * (slots - len(labels)) for labels in self.task_labels]
        self.register_buffer("task_channels", torch.tensor(channels, dtype=torch.int64), persistent=False)
        self.register_buffer("task_label_table", torch.tensor(table, dtype=torch.int64), persistent=False)
        self.register_buffer("task_sizes", torch.tensor(sizes, dtype=torch.int64), persistent=False)
        self.shared = _conv_bn_relu(in_channels, cfg.proposal_channels, cfg.proposal_shared_kernel)
        self.tasks = nn.ModuleList(
            _TaskHead(cfg.proposal_channels, len(labels), cfg.proposal_head_convs) for labels in self.task_labels
        )

    def forward(self, bev: torch.Tensor, dense_regression: bool = True) -> list[dict[str, torch.Tensor]]:
        x = self._shared_features(bev)
        if not dense_regression:
            return [{"heatmap": heat, "shared": x} for heat in self._heatmaps(x)]
        if self.convs > 1:
            return [task(x) for task in self.tasks]
        # Single-conv branches of all tasks: one conv with every task's outputs stacked.
        merged = conv2d(x, torch.cat([t.merged.weight for t in self.tasks]), torch.cat([t.merged.bias for t in self.tasks]), padding=1)
        parts = merged.split([t.merged.out_channels for t in self.tasks], dim=1)
        return [task.split(part) for task, part in zip(self.tasks, parts)]

    def _shared_features(self, bev: torch.Tensor) -> torch.Tensor:
        """The shared conv-BN-ReLU; in eval mode with the BatchNorm folded into the conv."""
        conv, norm, relu = self.shared
        if self.training or norm.running_var is None:
            return relu(norm(conv2d(bev, conv.weight, conv.bias, padding=conv.padding[0])))
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        bias = norm.bias - norm.running_mean * scale
        return conv2d(bev, conv.weight * scale.view(-1, 1, 1, 1), bias, padding=conv.padding[0]).relu_()

    def _heatmaps(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Only the heatmap logits of each task; for single convs, all tasks in one conv."""
        if self.convs > 1:
            return [task.branches["heatmap"](x) for task in self.tasks]
        weight = torch.cat([t.merged.weight[: t.num_classes] for t in self.tasks])
        bias = torch.cat([t.merged.bias[: t.num_classes] for t in self.tasks])
        return list(conv2d(x, weight, bias, padding=1).split([t.num_classes for t in self.tasks], dim=1))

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
            total = total + heatmap_focal_loss(pred["heatmap"], target)
            regression = torch.cat([pred[name] for name, _ in REGRESSION_HEADS], dim=1)  # (B, 10, H, W)
            at_centres = regression[target.batch, :, target.rows, target.cols]  # (M, 10)
            l1 = (at_centres.float() - target.boxes).abs() * self.code_weights
            total = total + self.regression_weight * l1.sum() / (target.boxes.shape[0] + 1e-4)
        return total

    # ----------------------------------------------------------------- decode

    def decode(self, preds: list[dict[str, torch.Tensor]], score_threshold: float) -> list[Proposals]:
        """Top-k per task of the max-pool-NMSed sigmoid heatmaps; scores below the threshold dropped.

        Returns one :class:`Proposals` per sample, in task order, each task's in
        descending score; boxes are 9-dim, detached. See :func:`decode_proposals`.
        """
        return decode_proposals([self], [preds], score_threshold)[0]


@torch.no_grad()
def decode_proposals(
    heads: Sequence[CenterPointHead], preds: Sequence[list[dict[str, torch.Tensor]]], score_threshold: float
) -> list[list[Proposals]]:
    """The proposals ``[head][sample]`` of heads with one task layout (IFG's LiDAR and camera heads).

    Per head, task and sample: the top ``proposals_per_task`` cells and classes of
    the task's sigmoid heatmaps after ``nms_kernel`` max-pool NMS, scores below
    ``score_threshold`` dropped. All heads, tasks and samples are decoded at once:
    the ranked peaks of every task (:func:`_task_peaks`: one Rust pass on the CPU),
    the regression at the selected cells, one transfer of the keep mask to the host
    (the only sync on CUDA; the regression is skipped when nothing is kept). The
    result equals a loop over tasks and samples with ``max_pool2d`` (up to the order
    of tied scores).
    """
    head = heads[0]
    layout = (head.task_labels, head.top_k, head.nms_kernel, head.grid)
    if any((h.task_labels, h.top_k, h.nms_kernel, h.grid) != layout for h in heads):
        raise ValueError("decode_proposals: the heads must share task groups, proposals_per_task, NMS kernel and grid")
    groups = len(heads)
    maps = [_class_maps([p["heatmap"] for p in pred]) for pred in preds]  # per head: all its classes (B, n, H, W)
    b, _, h, w = maps[0].shape
    peaks = _task_peaks([m.detach().float() for m in maps], head, score_threshold)
    if peaks is None:  # nothing reaches the threshold (untrained heads at gamma 0.7)
        return _no_proposals(maps[0], b, groups)
    scores, slot, pixel = peaks  # (B, G, T, K)
    rows, cols = pixel // w, pixel % w
    keep = ((slot >= 0) & (scores >= score_threshold)).cpu()  # the one host transfer
    if not keep.any():  # nothing to regress
        return _no_proposals(scores, b, groups)
    if all("shared" in pred[0] for pred in preds):
        regression = regression_at_cells(heads, [pred[0]["shared"] for pred in preds], rows, cols)
    else:
        regression = torch.stack([_gather_regression(pred, pixel[:, g]) for g, pred in enumerate(preds)], dim=1)
    boxes = _boxes_from_regression(regression, rows, cols, head.grid)  # (B, G, T, K, 9)
    labels = head.task_label_table.expand(b, groups, -1, -1).gather(3, slot.clamp(min=0))
    flat = _split_samples(*(t.flatten(0, 1).flatten(1, 2) for t in (boxes, scores, labels, keep)))  # rows (B * G, T * K)
    return [flat[g::groups] for g in range(groups)]


def _class_maps(parts: list[torch.Tensor]) -> torch.Tensor:
    """The tasks' heatmaps ``(B, n_t, H, W)`` as one ``(B, sum n_t, H, W)`` map: the tensor they
    are consecutive channel slices of (a single heatmap conv split by task), else a copy."""
    base = parts[0]._base
    if base is not None and base.dim() == 4 and all(p._base is base and p.stride() == base.stride() for p in parts):
        starts = [sum(p.shape[1] for p in parts[:t]) for t in range(len(parts))]
        offsets = [base.storage_offset() + start * base.stride(1) for start in starts]
        if [p.storage_offset() for p in parts] == offsets and sum(p.shape[1] for p in parts) == base.shape[1]:
            return base
    return torch.cat(parts, dim=1)


def _task_peaks(maps: list[torch.Tensor], head: CenterPointHead, threshold: float) -> tuple[torch.Tensor, ...] | None:
    """``(scores, slot, pixel)``, each ``(B, G, T, K)``: per sample, head ``g`` and task of
    the head's logits ``maps[g] (B, n, H, W)`` (its tasks' classes on the channel axis),
    the top ``K`` of ``sigmoid`` after ``nms_kernel`` max-pool NMS over the task's
    classes and cells (non-peaks score 0); ``slot`` is the class within the task, ``-1``
    past its cells. ``None`` when no score can reach ``threshold``.

    On the CPU one Rust pass per head (:func:`dgfusion.ops.heatmap_peaks`) finds and
    ranks the peaks of logit at least ``logit(threshold)``; elsewhere torch ops do the
    same densely. The margins cover rounding differences between sigmoids; the exact
    threshold is applied to the scores afterwards.
    """
    return (_task_peaks_cpu if maps[0].device.type == "cpu" else _task_peaks_dense)(maps, head, threshold)


def _task_peaks_cpu(maps: list[torch.Tensor], head: CenterPointHead, threshold: float) -> tuple[torch.Tensor, ...] | None:
    """:func:`_task_peaks` in one Rust pass over each head's logits."""
    floor = -math.inf if threshold <= 0 else math.inf if threshold >= 1 else math.log(threshold / (1 - threshold)) - 1e-3
    sizes = [len(labels) for labels in head.task_labels]
    found = [ops.heatmap_peaks(m.contiguous(), head.nms_kernel, head.top_k, floor, groups=sizes) for m in maps]
    logits = torch.stack([p.logits for p in found], dim=1)
    if threshold > 0 and not bool((logits > -math.inf).any()):
        return None
    return logits.sigmoid_(), torch.stack([p.channels for p in found], dim=1), torch.stack([p.cells for p in found], dim=1)


def _task_peaks_dense(maps: list[torch.Tensor], head: CenterPointHead, threshold: float) -> tuple[torch.Tensor, ...] | None:
    """:func:`_task_peaks` in torch ops on any device: dense peaks per class, then a top-k
    over each task's class lists (a task's top k lie in the union of its classes' top k)."""
    heat = torch.cat(maps, dim=1)  # (B, G * n, H, W)
    (b, channels), groups, tasks = heat.shape[:2], len(maps), len(head.task_labels)
    # The global maximum is a peak and sigmoid is monotonic: one host sync tells.
    if float(torch.sigmoid(heat.amax())) < threshold - 1e-6:
        return None
    class_scores, class_pixels = dense_class_peaks(heat, head.nms_kernel, head.top_k)  # (B, G * n, k)
    k = class_scores.shape[2]
    # Channel of each (head, task, class slot); padded slots read the -inf filler at index G * n.
    per_head = channels // groups
    slots = head.task_channels.unsqueeze(0) + per_head * torch.arange(groups, device=heat.device).view(-1, 1, 1)
    slots = torch.where(head.task_channels == per_head, channels, slots).flatten()  # (G * T * S,)
    filler = class_scores.new_full((b, 1, k), float("-inf"))
    per_task = torch.cat((class_scores, filler), dim=1)[:, slots].reshape(b, groups * tasks, -1)
    scores, index = per_task.topk(min(head.top_k, per_task.shape[2]), dim=2)  # (B, G * T, K)
    pixels = torch.cat((class_pixels, class_pixels[:, :1]), dim=1)[:, slots].reshape(per_task.shape)
    slot = index // k
    slot = torch.where(slot < head.task_sizes.repeat(groups).view(1, -1, 1), slot, -1)
    shape = (b, groups, tasks, -1)
    return scores.view(shape), slot.view(shape), pixels.gather(2, index).view(shape)


def _no_proposals(like: torch.Tensor, samples: int, heads: int) -> list[list[Proposals]]:
    none = Proposals(like.new_zeros((0, 9), dtype=torch.float32), like.new_zeros(0, dtype=torch.float32), like.new_zeros(0, dtype=torch.int64))
    return [[none] * samples for _ in range(heads)]


def regression_at_cells(
    heads: Sequence[CenterPointHead], shared: Sequence[torch.Tensor], rows: torch.Tensor, cols: torch.Tensor
) -> torch.Tensor:
    """The regression ``(B, G, T, K, 10)`` of head ``g``'s task ``t`` at cells ``rows, cols (B, G, T, K)``
    of its shared map ``shared[g] (B, C, H, W)``, computed at those cells only.

    Around each cell, the ``S x S`` window (``S = 2 convs + 1``, the branches'
    receptive field) of the shared map is gathered, zero outside the map. The
    branches' layers then run as valid convs on the windows, all heads and tasks at
    once (they are conv groups), and the intermediate positions outside the map are
    zeroed: the zero padding of the dense convs, so this is the heads' ``forward``
    at those cells. BatchNorm uses its running statistics, so with ``convs > 1`` the
    heads must be in eval mode.
    """
    convs = heads[0].convs
    if any(h.convs != convs for h in heads) or len({m.shape[1] for m in shared}) != 1:
        raise ValueError("regression_at_cells: the heads must share proposal_head_convs and proposal_channels")
    if convs > 1 and any(h.training for h in heads):
        raise ValueError("regression_at_cells: regression at the peaks needs eval-mode BatchNorm (proposal_head_convs > 1)")
    b, c, h, w = shared[0].shape
    _, groups, tasks, k = rows.shape
    offsets = torch.arange(-convs, convs + 1, device=rows.device)
    size = offsets.numel()
    wr = rows[..., None, None] + offsets.view(size, 1)  # (B, G, T, K, S, 1)
    wc = cols[..., None, None] + offsets.view(1, size)  # (B, G, T, K, 1, S)
    wr_in, wc_in = wr.clamp(0, h - 1), wc.clamp(0, w - 1)
    inside = (wr_in == wr) & (wc_in == wc)  # (B, G, T, K, S, S)
    sample = torch.arange(b, device=rows.device).view(b, 1, 1, 1, 1)
    windows = torch.stack([m[sample, :, wr_in[:, g], wc_in[:, g]] for g, m in enumerate(shared)], dim=1)  # (B, G, T, K, S, S, C)
    windows = windows * inside.unsqueeze(-1)
    units = groups * tasks  # (head, task) pairs are the conv groups
    y = windows.permute(0, 3, 1, 2, 6, 4, 5).reshape(b * k, units * c, size, size)
    inside = inside.permute(0, 3, 1, 2, 4, 5).reshape(b * k, units, 1, size, size)
    plans = [task.regression_layers() for head in heads for task in head.tasks]
    for depth, layer in enumerate(plans[0]):
        per_unit = [plan[depth] for plan in plans]
        weight = torch.cat([p.weight for p in per_unit]).to(y.dtype)
        bias = None if layer.bias is None else torch.cat([p.bias for p in per_unit]).to(y.dtype)
        y = _valid_conv3x3(y, weight, bias, units * layer.groups)
        if layer.norm is not None:
            stats = [torch.cat([p.norm[i] for p in per_unit]) for i in range(4)]
            y = F.relu(F.batch_norm(y, *stats, training=False, eps=layer.norm[4]))
            mask = inside[..., depth + 1 : size - depth - 1, depth + 1 : size - depth - 1]
            y = (y.view(b * k, units, -1, *mask.shape[-2:]) * mask).flatten(1, 2)
    return y.view(b, k, groups, tasks, -1).permute(0, 2, 3, 1, 4).float()


def _valid_conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, groups: int) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, groups=groups)`` (no padding) for many small windows ``x (N, C, S, S)``.

    As im2col (strided views) and one batched matmul over the groups: on windows of 3
    to 5 cells this is several times faster than the CPU convolution's set-up for a
    fresh (stacked) weight.
    """
    n, channels, size, _ = x.shape
    out = size - 2
    patches = x.unfold(2, 3, 1).unfold(3, 3, 1)  # (N, C, out, out, 3, 3) view
    cols = patches.permute(0, 1, 4, 5, 2, 3).reshape(n, groups, channels // groups * 9, out * out)  # (channel, ky, kx) rows
    y = torch.einsum("ngkl,gok->ngol", cols, weight.reshape(groups, -1, channels // groups * 9)).reshape(n, -1, out, out)
    return y if bias is None else y + bias.view(1, -1, 1, 1)


def _gather_regression(preds: list[dict[str, torch.Tensor]], cells: torch.Tensor) -> torch.Tensor:
    """The dense regression maps of each task ``t`` at its flat cells ``cells[:, t] (B, K)`` -> ``(B, T, K, 10)``."""
    out = []
    for t, pred in enumerate(preds):
        maps = torch.cat([pred[name].float() for name, _ in REGRESSION_HEADS], dim=1)
        b, n = maps.shape[:2]
        out.append(maps.reshape(b, n, -1).gather(2, cells[:, t].unsqueeze(1).expand(-1, n, -1)).transpose(1, 2))
    return torch.stack(out, dim=1)


def _boxes_from_regression(regression: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """``(..., 10)`` CenterPoint regression at integer cells ``rows, cols (...)`` -> ``(..., 9)`` boxes."""
    reg, z, dim, rot, vel = regression.split([n for _, n in REGRESSION_HEADS], dim=-1)
    xy = grid.to_metric(torch.stack((rows + reg[..., 1], cols + reg[..., 0]), dim=-1))
    yaw = torch.atan2(rot[..., 0], rot[..., 1]).unsqueeze(-1)
    return torch.cat((xy, z, dim.clamp(-LOG_DIM_LIMIT, LOG_DIM_LIMIT).exp(), yaw, vel), dim=-1)


def _split_samples(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, keep: torch.Tensor) -> list[Proposals]:
    """Per sample the rows of ``boxes (B, N, 9)``, ``scores (B, N)``, ``labels (B, N)`` where the
    host mask ``keep (B, N)`` is set."""
    counts = keep.sum(dim=1).tolist()
    index = keep.flatten().nonzero().squeeze(1).to(boxes.device)
    parts = [t.flatten(0, 1)[index].split(counts) for t in (boxes, scores, labels)]
    return [Proposals(*sample) for sample in zip(*parts)]


def heatmap_focal_loss(logits: torch.Tensor, target: TaskTargets) -> torch.Tensor:
    """CenterPoint's FastFocalLoss (alpha 2, beta 4), normalised by the number of objects.

    ``logits (B, n_cls, H, W)``; positives at each object's centre cell and class
    (once per object: two objects in one cell count twice, as in CenterPoint).
    """
    pred = clamp_sigmoid(logits.float())
    negative = gaussian_focal_negative(pred, target.heatmap).sum()
    num_pos = target.batch.shape[0]
    if num_pos == 0:
        return negative
    positive = gaussian_focal_positive(pred[target.batch, target.classes, target.rows, target.cols]).sum()
    return (positive + negative) / num_pos
