"""Hungarian assignment in line with decoding (``head.heatmap_cost_weight``): the wrong matches it prevents.

Costs by hand with the default weights (w_cls 0.15, w_reg 0.25, w_iou 0.25, focal alpha 0.25,
gamma 2): the focal cost of probability p is ``0.25 (1 - p)^2 (-ln p) - 0.75 p^2 (-ln(1 - p))``.
"""

from __future__ import annotations

import pytest
import torch

from dgfusion.config import get_config
from dgfusion.models.config import HeadConfig
from dgfusion.models.heads.assigner import hungarian_assign

PCR = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
BUS, PEDESTRIAN, CONE = 3, 8, 9
# The pair of the seed-1 overfit of benchmarks/learn_check.py: a pedestrian and a cone 5.6 m apart.
PAIR = torch.tensor([
    [-13.5, 4.97, -1.0, 0.76, 0.65, 1.71, 0.2, 0.0, 0.0],
    [-8.95, 8.42, -1.3, 0.39, 0.42, 1.12, -3.0, 0.0, 0.0],
])  # fmt: skip
PAIR_LABELS = torch.tensor([PEDESTRIAN, CONE])


def _swapped_queries():
    """Query 0 sits on the pedestrian's heatmap peak (class pedestrian, score 0.95) but predicts
    the cone (its box, class cone at p = 0.86); query 1, on the cone's peak (0.92), the pedestrian."""
    boxes = PAIR[[1, 0]].clone()
    logits = torch.full((2, 10), -4.0)
    logits[0, CONE] = logits[1, PEDESTRIAN] = 1.8  # sigmoid 0.86
    return logits, boxes, torch.tensor([PEDESTRIAN, CONE]), torch.tensor([0.95, 0.92])


def test_without_heatmap_cost_the_swap_is_the_cheapest_assignment():
    # Per pair: crossed = 0.15 * (0.0008 - 1.078) (p = 0.86) + 0 (BEV L1) - 0.25 * 1 (IoU) = -0.41;
    # straight = 0.15 * 0.969 (p = 0.018) + 0.25 * 8.0 / 102.4 - 0 = +0.16. Totals -0.82 vs +0.33.
    logits, boxes, _, _ = _swapped_queries()
    assigned, ious = hungarian_assign(logits, boxes, PAIR, PAIR_LABELS, PCR)
    assert assigned.tolist() == [1, 0]  # each query on the GT of the other class: neither decodes right
    torch.testing.assert_close(ious, torch.ones(2), atol=1e-4, rtol=0)


def test_heatmap_cost_keeps_queries_on_their_class():
    # crossed -0.82 + 2 * 1.0 (other class: h = 0) = 1.18 > straight 0.33 + (1 - 0.95) + (1 - 0.92) = 0.46
    logits, boxes, labels, heat = _swapped_queries()
    assigned, ious = hungarian_assign(logits, boxes, PAIR, PAIR_LABELS, PCR, query_labels=labels, query_heat=heat, heatmap_weight=1.0)
    assert assigned.tolist() == [0, 1]
    assert (ious == 0).all()  # the predicted boxes are still on the other object


def test_heatmap_cost_prefers_the_peak_query():
    # An axis-aligned 10 x 2.5 x 3 m bus. Query 0, two cells off the peak (h = 0.04), predicts it
    # exactly at p = 0.82: 0.15 * (0.0017 - 0.855) - 0.25 = -0.378. Query 1, on the peak (h = 0.92),
    # 1 m off along the bus (IoU 9 / 11) at p = 0.076: 0.15 * 0.550 + 0.25 / 102.4 - 0.25 * 0.818 = -0.119.
    gt = torch.tensor([[6.0, 9.0, -0.2, 10.0, 2.5, 3.0, 0.0, 0.0, 0.0]])
    boxes = torch.cat((gt, gt + torch.tensor([1.0, 0, 0, 0, 0, 0, 0, 0, 0])))
    logits = torch.full((2, 10), -4.0)
    logits[0, BUS], logits[1, BUS] = 1.5, -2.5
    labels, heat = torch.tensor([BUS, BUS]), torch.tensor([0.04, 0.92])
    assert hungarian_assign(logits, boxes, gt, torch.tensor([BUS]), PCR)[0].tolist() == [0, -1]
    # + (1 - h): query 0 -0.378 + 0.96 = 0.582, query 1 -0.119 + 0.08 = -0.039
    assigned, ious = hungarian_assign(logits, boxes, gt, torch.tensor([BUS]), PCR, query_labels=labels, query_heat=heat, heatmap_weight=1.0)
    assert assigned.tolist() == [-1, 0]
    assert ious[1].item() == pytest.approx(9 / 11, abs=1e-4)


def test_heatmap_cost_is_neutral_among_queries_of_other_classes():
    # No query has the cone's class: both pay the full term and the usual costs pick the box on it.
    boxes = torch.stack((PAIR[1] + torch.tensor([9.0, 0, 0, 0, 0, 0, 0, 0, 0]), PAIR[1]))
    logits = torch.full((2, 10), -4.0)
    labels, heat = torch.tensor([0, 0]), torch.tensor([0.9, 0.1])
    assigned, _ = hungarian_assign(logits, boxes, PAIR[1:], PAIR_LABELS[1:], PCR, query_labels=labels, query_heat=heat, heatmap_weight=1.0)
    assert assigned.tolist() == [-1, 0]


def test_heatmap_cost_needs_query_labels_and_heat():
    logits, boxes, labels, _ = _swapped_queries()
    with pytest.raises(ValueError, match="query_labels and query_heat"):
        hungarian_assign(logits, boxes, PAIR, PAIR_LABELS, PCR, query_labels=labels, heatmap_weight=1.0)


def test_small_configs_use_it_paper_configs_keep_transfusion():
    assert get_config("bevfusion_small").head.heatmap_cost_weight == get_config("dgfusion_small").head.heatmap_cost_weight == 1.0
    assert get_config("bevfusion_paper").head.heatmap_cost_weight == get_config("dgfusion_paper").head.heatmap_cost_weight == 0.0


def test_negative_heatmap_cost_weight_is_refused():
    with pytest.raises(ValueError, match="head.heatmap_cost_weight"):
        HeadConfig(heatmap_cost_weight=-0.5)
