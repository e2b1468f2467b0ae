"""Heatmap peaks (`dgfusion.ops.heatmap_peaks`): max-pool NMS and top-k per channel group in one Rust pass."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dgfusion import ops
from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.config import DGFusionConfig
from dgfusion.models.heads.centerpoint import CenterPointHead, _class_maps, _task_peaks, _task_peaks_cpu, _task_peaks_dense
from dgfusion.models.heads.peaks import dense_class_peaks


def dense_reference(heat: torch.Tensor, kernel: int, k: int, groups: list[int]) -> tuple[torch.Tensor, ...]:
    """max_pool2d NMS on the logits, then per group a stable descending sort of its
    ``(channel, cell)`` pairs (ties: lower channel, then lower cell); non-peaks at -inf."""
    b, c, h, w = heat.shape
    peak = heat == F.max_pool2d(heat, kernel, 1, kernel // 2)
    masked = torch.where(peak, heat, torch.full_like(heat, -math.inf))
    out = []
    for part in masked.split(groups, dim=1):
        order = torch.sort(part.reshape(b, -1), dim=1, descending=True, stable=True)
        kk = min(k, max(groups) * h * w)
        values, index = order.values[:, :kk], order.indices[:, :kk]
        out.append((values, index // (h * w), index % (h * w)))
    return tuple(torch.stack([o[i] for o in out], dim=1) for i in range(3))


@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_peaks_equal_max_pool_and_a_stable_sort(kernel):
    gen = torch.Generator().manual_seed(kernel)
    # Rounded logits make plateaus and ties; 37 x 23 is not a multiple of the scan width.
    heat = (torch.randn(2, 3, 37, 23, generator=gen) * 2).round()
    got = ops.heatmap_peaks(heat, kernel, 12)
    want = dense_reference(heat, kernel, 12, [1, 1, 1])
    assert got.logits.shape == (2, 3, 12) and got.cells.dtype == torch.int64
    for g, wnt in zip((got.logits, got.channels, got.cells), want):
        assert torch.equal(g, wnt)
    # Groups of classes rank across their channels.
    got = ops.heatmap_peaks(heat, kernel, 12, groups=[2, 1])
    want = dense_reference(heat, kernel, 12, [2, 1])
    for g, wnt in zip((got.logits, got.channels, got.cells), want):
        assert torch.equal(g, wnt)


def test_scores_equal_the_dense_torch_decoding():
    gen = torch.Generator().manual_seed(3)
    heat = torch.randn(2, 20, 64, 64, generator=gen) * 2
    peaks = ops.heatmap_peaks(heat, 3, 20)
    scores, pixels = dense_class_peaks(heat, 3, 20)
    assert torch.equal(peaks.cells, pixels)
    assert torch.equal(peaks.logits.sigmoid(), scores)


def test_task_selection_equals_the_torch_path():
    """The decoder's CPU (Rust) selection equals the torch path it runs on other devices."""
    grid = BevGrid(x_min=-8.0, y_min=-8.0, x_max=8.0, y_max=8.0, cell=0.5)
    head = CenterPointHead(4, DGFusionConfig(proposal_channels=4, proposals_per_task=6), grid)
    gen = torch.Generator().manual_seed(5)
    # Two heads of the six nuScenes tasks (10 classes); the camera one channels-last, as in the model.
    maps = [torch.randn(2, 10, 32, 32, generator=gen) * 2 for _ in range(2)]
    maps[1] = maps[1].contiguous(memory_format=torch.channels_last)
    for threshold in (0.0, 0.6, 0.95):
        got = _task_peaks_cpu(maps, head, threshold)
        want = _task_peaks_dense(maps, head, threshold)
        assert all(g.shape == w.shape == (2, 2, 6, 6) for g, w in zip(got, want))
        keep = (want[1] >= 0) & (want[0] >= threshold)
        for g, w in zip(got, want):
            assert torch.equal(g[keep], w[keep])
        assert bool((got[0][~keep] < threshold).all())
    low = [m - 100.0 for m in maps]
    assert _task_peaks(low, head, 0.7) is None and _task_peaks_dense(low, head, 0.7) is None


def test_short_lists_end_in_fillers_then_void():
    heat = np.zeros((1, 3, 3), np.float32)
    heat[0, 1, 1] = 5.0  # every kernel-3 window holds the centre: the only peak
    p = ops.heatmap_peaks(heat, 3, 4)
    assert isinstance(p.logits, np.ndarray) and p.logits.shape == (1, 4)
    assert p.logits[0].tolist() == [5.0, -math.inf, -math.inf, -math.inf]
    assert p.cells[0].tolist() == [4, 0, 1, 2] and p.channels[0].tolist() == [0] * 4
    # A single (H, W) map; k beyond the map: every cell once.
    p = ops.heatmap_peaks(heat[0], 3, 100)
    assert p.logits.shape == (1, 9) and sorted(p.cells[0].tolist()) == list(range(9))
    # Groups of different sizes: k' follows the largest; the smaller one ends in void entries.
    p = ops.heatmap_peaks(np.zeros((3, 1, 2), np.float32), 1, 10, groups=[1, 2])
    assert p.logits.shape == (2, 4)
    assert p.channels.tolist() == [[0, 0, -1, -1], [0, 0, 1, 1]]
    # A threshold above every logit: fillers only.
    p = ops.heatmap_peaks(heat, 3, 2, min_logit=6.0)
    assert bool(np.isneginf(p.logits).all())


def test_nan_is_never_a_peak_nor_next_to_one():
    heat = np.array([[1.0, np.nan, 0.0, -1.0, -2.0], [5.0, 2.0, 3.0, -3.0, 4.0]], np.float32)
    p = ops.heatmap_peaks(heat, 3, 2)
    # Windows of kernel 3 around columns 0-2 hold the NaN; column 4's 4.0 is the one peak.
    assert p.logits[0].tolist() == [4.0, -math.inf] and p.cells[0, 0] == 9


def test_thread_count_does_not_change_the_result():
    heat = np.random.default_rng(0).normal(size=(6, 50, 50)).astype(np.float32)
    before = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = ops.heatmap_peaks(heat, 3, 9, groups=[2, 3, 1])
        ops.set_num_threads(2)
        two = ops.heatmap_peaks(heat, 3, 9, groups=[2, 3, 1])
    finally:
        ops.set_num_threads(before)
    assert all(np.array_equal(getattr(one, f), getattr(two, f)) for f in ("logits", "channels", "cells"))


def test_bad_arguments_name_themselves():
    heat = np.zeros((2, 4, 4), np.float32)
    with pytest.raises(ValueError, match="heat"):
        ops.heatmap_peaks(np.zeros(5, np.float32), 3, 2)
    with pytest.raises(ValueError, match="kernel"):
        ops.heatmap_peaks(heat, 2, 2)
    with pytest.raises(ValueError, match="kernel"):
        ops.heatmap_peaks(heat, -1, 2)
    with pytest.raises(TypeError, match="k:"):
        ops.heatmap_peaks(heat, 3, 1.5)
    with pytest.raises(ValueError, match="k:"):
        ops.heatmap_peaks(heat, 3, 2**64)
    with pytest.raises(ValueError, match="min_logit"):
        ops.heatmap_peaks(heat, 3, 2, min_logit=float("nan"))
    with pytest.raises(ValueError, match="groups"):
        ops.heatmap_peaks(heat, 3, 2, groups=[1, 2])
    with pytest.raises(ValueError, match="groups"):
        ops.heatmap_peaks(heat, 3, 2, groups=[2, 0])
    for groups in (2, "2", [1.5, 0.5], [True, True]):
        with pytest.raises(TypeError, match="groups"):
            ops.heatmap_peaks(heat, 3, 2, groups=groups)
    with pytest.raises(TypeError, match="heat"):
        ops.heatmap_peaks(torch.zeros(2, 4, 4, device="meta"), 3, 2)
    with pytest.raises(TypeError, match="heat"):
        ops.heatmap_peaks(np.array([["a"]]), 3, 2)
    empty = ops.heatmap_peaks(np.zeros((0, 2, 4, 4), np.float32), 3, 2)
    assert empty.logits.shape == empty.cells.shape == (0, 2, 2)
    none = ops.heatmap_peaks(heat, 3, 0)
    assert none.logits.shape == (2, 0)


@pytest.mark.parametrize("shape", [(2, 3, 0, 16), (1, 3, 0, 0), (3, 5, 0)])
def test_maps_of_no_cells_give_no_entries(shape):
    # k' = min(k, max(groups) * H * W) = 0: one empty row per group.
    out = ops.heatmap_peaks(np.zeros(shape, np.float32), 3, 10, groups=[1, 2])
    assert out.logits.shape == out.channels.shape == out.cells.shape == (*shape[:-3], 2, 0)


def test_a_k_beyond_the_map_ranks_every_cell():
    # kernel 1: every cell is a peak, so k >= H * W lists them all in descending order.
    heat = np.random.default_rng(0).standard_normal((1, 64, 64)).astype(np.float32)
    out = ops.heatmap_peaks(heat, 1, 10**6)
    order = np.argsort(-heat.reshape(-1), kind="stable")
    assert out.logits.shape == (1, 64 * 64)
    np.testing.assert_array_equal(out.cells[0], order)
    np.testing.assert_array_equal(out.logits[0], heat.reshape(-1)[order])


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last])
def test_class_maps_reuse_the_conv_output_only_when_the_parts_tile_it(memory_format):
    conv = torch.randn(2, 5, 6, 7).contiguous(memory_format=memory_format)
    parts = list(conv.split([1, 2, 2], dim=1))
    assert _class_maps(parts) is conv
    # Reordered, partial or replaced parts are copied (the caller's tensors win).
    for other in ([parts[1], parts[0], parts[2]], parts[:2], [parts[0], parts[1], torch.zeros(2, 2, 6, 7)]):
        merged = _class_maps(other)
        assert merged is not conv and torch.equal(merged, torch.cat(other, dim=1))
