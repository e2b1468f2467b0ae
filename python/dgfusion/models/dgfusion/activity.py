"""How busy DGFusion's instance modules are: how often the EIP / C-HIP / L-HIP of a sample are
non-empty, and their mean sizes (from ``model.last_matches`` after each forward).

With gamma above what the proposal heads score, every pair set stays empty and PGIE /
IGPE do nothing; training logs (``"instances"`` in ``log.jsonl`` step records) and
``dgfusion evaluate`` (``instance_activity`` in ``metrics.json``) report these figures
so that a run shows whether the dual-guided modules worked.

In evaluation DGFusion also measures how much PGIE and IGPE changed the map each acts on
(``model.last_enhancement``, one :class:`SampleEnhancement` per sample, from
:func:`measure_enhancement`): pairs can form and still change a map by a fraction of a
percent, mostly far from any object; :class:`InstanceActivity` averages these figures too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

import torch

from dgfusion.conventions import BevGrid

PAIR_KINDS = ("eip", "c_hip", "l_hip")
NEAR_GT_RADIUS = 2.0  # m, BEV distance from a GT box centre


@dataclass(frozen=True)
class SampleEnhancement:
    """How much PGIE and IGPE changed one sample's maps (see :func:`map_change`).

    ``*_change``: ``||after - before||_F / ||before||_F``; ``*_cells``: fraction of the BEV
    cells whose feature vector changed; ``*_near_gt_share``: share of the change (summed
    per-cell L2 norms) in cells within :data:`NEAR_GT_RADIUS` of a GT box centre;
    ``near_gt_cells``: the fraction of cells that are, the share's no-preference baseline.
    None: the module is off, the sample has no GT box (near-GT fields), or the module changed
    nothing (its share).
    """

    pgie_change: float | None = None
    pgie_cells: float | None = None
    pgie_near_gt_share: float | None = None
    igpe_change: float | None = None
    igpe_cells: float | None = None
    igpe_near_gt_share: float | None = None
    near_gt_cells: float | None = None


# summary() keys of the same names.
ENHANCEMENT_KEYS = tuple(f.name for f in fields(SampleEnhancement))
# Counter layout: samples, lidar instances, camera instances, then (non-empty samples, pairs) per
# kind, then (sum, samples measured) per enhancement key. One tensor, so that train.py's
# all-reduce of ``counts`` covers everything.
_PAIRS_END = 3 + 2 * len(PAIR_KINDS)
_SIZE = _PAIRS_END + 2 * len(ENHANCEMENT_KEYS)


def near_gt_mask(grid: BevGrid, centres: Sequence[torch.Tensor], radius: float = NEAR_GT_RADIUS,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """Per sample ``b`` the metric GT centres ``centres[b] (N_b, 2)`` ``(x, y)`` -> ``(B, H, W)`` bool,
    ``H x W`` = ``grid``: the cells whose centre (``grid.to_metric((r + 0.5, c + 0.5))``) lies within
    ``radius`` (inclusive) of one of the sample's centres; all False for a sample without any."""
    rows = torch.arange(grid.height, dtype=torch.float32, device=device) + 0.5
    cols = torch.arange(grid.width, dtype=torch.float32, device=device) + 0.5
    cells = grid.to_metric(torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)).reshape(-1, 2)
    masks = []
    for c in centres:
        c = c[:, :2].to(device=cells.device, dtype=torch.float32)
        if c.shape[0] == 0:
            masks.append(torch.zeros(cells.shape[0], dtype=torch.bool, device=cells.device))
        else:
            # Exact distances: cdist's matrix-product mode can move a cell across the radius.
            dist = torch.cdist(cells, c, compute_mode="donot_use_mm_for_euclid_dist")
            masks.append(dist.min(dim=1).values <= radius)
    return torch.stack(masks).reshape(len(masks), grid.height, grid.width)


def map_change(before: torch.Tensor, after: torch.Tensor, near: torch.Tensor | None = None) -> torch.Tensor:
    """Per sample, how much ``after`` differs from ``before`` (both ``(B, C, H, W)``) -> ``(B, 3)``.

    With ``D = after - before`` (in at least float32) and ``n[b, h, w] = ||D[b, :, h, w]||_2``:
    column 0 ``||D_b||_F / ||before_b||_F`` (0 when both are 0, inf when only ``before_b`` is);
    column 1 the fraction of the ``H * W`` cells with ``D[b, :, h, w] != 0`` in any channel;
    column 2 ``sum(n_b * near_b) / sum(n_b)`` for the ``(B, H, W)`` bool mask ``near`` (NaN when
    ``near`` is None or ``D_b`` is 0). No autograd; on the maps' device.
    """
    with torch.no_grad():
        dtype = torch.promote_types(before.dtype, torch.float32)
        d = after.to(dtype) - before.to(dtype)
        cell_norm = torch.linalg.vector_norm(d, dim=1)  # (B, H, W)
        total = cell_norm.sum(dim=(1, 2))
        diff = torch.linalg.vector_norm(cell_norm, dim=(1, 2))  # = ||D_b||_F
        base = torch.linalg.vector_norm(before.to(dtype), dim=(1, 2, 3))
        zero_base = torch.where(diff > 0, torch.full_like(diff, math.inf), torch.zeros_like(diff))
        relative = torch.where(base > 0, diff / torch.where(base > 0, base, torch.ones_like(base)), zero_base)
        cells = (d != 0).any(dim=1).to(dtype).mean(dim=(1, 2))
        if near is None:
            share = torch.full_like(total, math.nan)
        else:
            near_sum = (cell_norm * near.to(dtype)).sum(dim=(1, 2))
            share = torch.where(total > 0, near_sum / torch.where(total > 0, total, torch.ones_like(total)),
                                torch.full_like(total, math.nan))
        return torch.stack((relative, cells, share), dim=1)


def measure_enhancement(
    batch_size: int,
    grid: BevGrid,
    pgie: tuple[torch.Tensor, torch.Tensor] | None = None,
    igpe: tuple[torch.Tensor, torch.Tensor] | None = None,
    gt_centres: Sequence[torch.Tensor] | None = None,
) -> list[SampleEnhancement]:
    """One :class:`SampleEnhancement` per sample from the ``(before, after)`` maps ``(B, C, H, W)``
    of PGIE and of IGPE (None: that module is off, its fields None) and the per-sample metric GT
    centres ``(N_b, >= 2)`` (None: no GT; a sample without a box has None near-GT fields), all
    on ``grid``. One host sync in all."""
    maps = [m for m in (pgie, igpe) if m is not None]
    for before, after in maps:
        expected = (batch_size, before.shape[1], grid.height, grid.width)
        if before.shape != expected or after.shape != expected:
            raise ValueError(f"measure_enhancement: maps of shape {tuple(before.shape)} -> {tuple(after.shape)}, "
                             f"expected ({batch_size}, C, {grid.height}, {grid.width})")
    if gt_centres is not None and len(gt_centres) != batch_size:
        raise ValueError(f"measure_enhancement: GT centres of {len(gt_centres)} samples, expected {batch_size}")
    device = maps[0][0].device if maps else gt_centres[0].device if gt_centres else None
    near = has_gt = None
    with torch.no_grad():
        if gt_centres is not None:
            near = near_gt_mask(grid, gt_centres, device=device)
            has_gt = [c.shape[0] > 0 for c in gt_centres]
        parts = [map_change(b, a, near) for b, a in maps]
        if near is not None:
            parts.append(near.to(torch.float32).mean(dim=(1, 2)).unsqueeze(1))
        rows = torch.cat([p.double() for p in parts], dim=1).tolist() if parts else [[] for _ in range(batch_size)]
    out = []
    for b, row in enumerate(rows):
        values: dict[str, float | None] = {}
        for module, on in (("pgie", pgie is not None), ("igpe", igpe is not None)):
            if on:
                change, cells, share = row[:3]
                row = row[3:]
                gt = has_gt is not None and has_gt[b]
                values.update({f"{module}_change": change, f"{module}_cells": cells,
                               f"{module}_near_gt_share": share if gt and not math.isnan(share) else None})
        if has_gt is not None and has_gt[b]:
            values["near_gt_cells"] = row[0]
        out.append(SampleEnhancement(**values))
    return out


@dataclass
class InstanceActivity:
    """Summed counts over the samples seen; :meth:`summary` turns them into rates and means."""

    counts: torch.Tensor = field(default_factory=lambda: torch.zeros(_SIZE, dtype=torch.float64))

    def update(self, matches) -> None:
        """Adds the ``SampleMatches`` of one forward (a list, one per sample)."""
        for m in matches or ():
            row = [1.0, float(len(m.lidar_centres)), float(len(m.camera_centres))]
            for kind in PAIR_KINDS:
                n = float(len(getattr(m, kind)))
                row += [float(n > 0), n]
            self.counts[:_PAIRS_END] += torch.tensor(row, dtype=torch.float64)

    def update_enhancement(self, enhancement) -> None:
        """Adds the :class:`SampleEnhancement` of one forward (a list, one per sample; None or
        empty: nothing measured, e.g. in training); a None field is not counted."""
        for e in enhancement or ():
            row = torch.zeros(2 * len(ENHANCEMENT_KEYS), dtype=torch.float64)
            for i, key in enumerate(ENHANCEMENT_KEYS):
                value = getattr(e, key)
                if value is not None:
                    row[2 * i], row[2 * i + 1] = float(value), 1.0
            self.counts[_PAIRS_END:] += row

    def add(self, other: "InstanceActivity") -> None:
        self.counts += other.counts

    @property
    def samples(self) -> int:
        return int(self.counts[0])

    def summary(self) -> dict[str, float]:
        """``samples``, ``lidar_instances`` / ``camera_instances`` (mean per sample) and per pair kind
        ``<kind>_nonempty`` (fraction of samples with at least one pair) and ``<kind>_mean``
        (mean pairs per sample); empty when no sample was seen. Then each key of
        :data:`ENHANCEMENT_KEYS` measured at least once (:meth:`update_enhancement`): its mean
        over the samples where it was measured (fractions, not percent)."""
        n = self.samples
        if n == 0:
            return {}
        c = self.counts.tolist()
        out = {"samples": n, "lidar_instances": c[1] / n, "camera_instances": c[2] / n}
        for i, kind in enumerate(PAIR_KINDS):
            out[f"{kind}_nonempty"] = c[3 + 2 * i] / n
            out[f"{kind}_mean"] = c[4 + 2 * i] / n
        for i, key in enumerate(ENHANCEMENT_KEYS):
            total, measured = c[_PAIRS_END + 2 * i], c[_PAIRS_END + 2 * i + 1]
            if measured > 0:
                out[key] = total / measured
        return out

    def format(self) -> str:
        """One line, e.g. ``EIP non-empty in 40% of 10 samples (mean 1.2), C-HIP ...``, then the
        map changes when measured (``PGIE changes the camera map by 0.74% of its norm in 0.10% of the cells, ...``)."""
        s = self.summary()
        if not s:
            return "instance modules: no sample seen"
        parts = [f"{kind.upper().replace('_', '-')} non-empty in {100 * s[f'{kind}_nonempty']:.0f}% (mean {s[f'{kind}_mean']:.2f})"
                 for kind in PAIR_KINDS]
        line = (f"instance modules over {s['samples']} samples: " + ", ".join(parts)
                + f"; instances per sample: LiDAR {s['lidar_instances']:.2f}, camera {s['camera_instances']:.2f}")
        for module, target in (("pgie", "the camera map"), ("igpe", "F_L")):
            if f"{module}_change" in s:
                line += (f"; {module.upper()} changes {target} by {100 * s[f'{module}_change']:.2f}% of its norm "
                         f"in {100 * s[f'{module}_cells']:.2f}% of the cells")
                if f"{module}_near_gt_share" in s:
                    line += f", {100 * s[f'{module}_near_gt_share']:.1f}% of it near GT"
        if "near_gt_cells" in s:
            line += f" (cells within {NEAR_GT_RADIUS:g} m of a GT centre: {100 * s['near_gt_cells']:.1f}%)"
        return line


def has_instance_modules(model) -> bool:
    """The model records instance pairs (DGFusion with its Instance Match Modules on)."""
    return hasattr(model, "last_matches") and getattr(getattr(model, "dg", None), "use_instance_match", False)
