"""TransFusion head: targets, query selection, Hungarian assignment, box coding, losses, decoding."""

from __future__ import annotations

import math

import torch
from model_toys import random_boxes

from dgfusion.conventions import BevGrid
from dgfusion.models.config import HeadConfig
from dgfusion.models.heads.assigner import focal_cost, hungarian_assign
from dgfusion.models.heads.losses import gaussian_focal_loss, sigmoid_focal_loss
from dgfusion.models.heads.peaks import local_maxima
from dgfusion.models.heads.targets import draw_gaussian, gaussian_radius
from dgfusion.models.heads.transfusion import TransFusionHead, decode_boxes, encode_boxes

GRID = BevGrid(-12.8, -12.8, 12.8, 12.8, 0.8)  # 32 x 32
PCR = (-12.8, -12.8, -5.0, 12.8, 12.8, 3.0)


def small_head(**overrides) -> TransFusionHead:
    cfg = HeadConfig(num_proposals=20, hidden_channels=16, num_heads=2, ffn_channels=32, head_conv=16, **overrides)
    return TransFusionHead(8, cfg, GRID, PCR)


def test_encode_then_decode_returns_the_boxes():
    boxes, _ = random_boxes(50, torch.Generator().manual_seed(0), extent=12.0)
    torch.testing.assert_close(decode_boxes(encode_boxes(boxes, GRID), GRID), boxes, atol=1e-5, rtol=1e-5)


def test_heatmap_target_peaks_at_gt_centres():
    head = small_head()
    boxes = torch.tensor(
        [[2.1, -3.3, 0.0, 4.0, 1.8, 1.5, 0.3, 0, 0], [-9.5, 7.7, 0.0, 0.6, 0.6, 1.7, 0.0, 0, 0], [6.0, 6.0, 0.0, 2.0, 2.0, 1.0, 1.0, 0, 0]]
    )
    labels = torch.tensor([0, 8, 0])
    hm = head.heatmap_targets(boxes, labels)
    assert hm.shape == (10, 32, 32)
    for box, label in zip(boxes, labels):
        row, col = int((box[1] + 12.8) // 0.8), int((box[0] + 12.8) // 0.8)
        assert hm[label, row, col] == 1.0
    assert int(hm.eq(1).sum()) == 3 and hm[[c for c in range(10) if c not in (0, 8)]].abs().sum() == 0
    assert hm.max() <= 1.0


def test_gaussian_is_radius_truncated_with_sigma_diameter_over_six():
    hm = torch.zeros(9, 9)
    draw_gaussian(hm, 4, 4, 2)
    sigma = 5 / 6
    assert hm[4, 4] == 1.0 and hm[4, 7] == 0.0 and hm[1, 4] == 0.0
    assert math.isclose(float(hm[4, 6]), math.exp(-4 / (2 * sigma**2)), rel_tol=1e-6)
    torch.testing.assert_close(hm, hm.T)
    corner = torch.zeros(4, 4)
    draw_gaussian(corner, 0, 0, 2)  # clipped at the map edge
    assert corner[0, 0] == 1.0 and corner[3, 3] == 0.0


def test_gaussian_radius_hand_computed():
    # CenterPoint / CornerNet formula for a 10 x 10 box at overlap 0.1: the third root
    # (-b3 + sqrt(b3^2 - 4 a3 c3)) / 2 with a3 = 0.4, b3 = -4, c3 = -90 is the smallest.
    assert math.isclose(gaussian_radius(10.0, 10.0, 0.1), (-4 + math.sqrt(160)) / 2, rel_tol=1e-9)
    assert math.isclose(gaussian_radius(5.0, 2.0, 0.1), gaussian_radius(2.0, 5.0, 0.1))


def test_local_maxima_keeps_peaks_and_exempt_classes():
    heat = torch.zeros(1, 10, 6, 6)
    blob = torch.tensor([[0.2, 0.4, 0.2], [0.4, 0.9, 0.4], [0.2, 0.4, 0.2]])
    heat[0, 0, 1:4, 1:4] = blob
    heat[0, 8, 1:4, 1:4] = blob
    out = local_maxima(heat, 3, (8, 9))
    assert out[0, 0].count_nonzero() == 1 and out[0, 0, 2, 2] == 0.9
    torch.testing.assert_close(out[0, 8], heat[0, 8])


def test_hungarian_recovers_a_known_permutation():
    gen = torch.Generator().manual_seed(3)
    gt, labels = random_boxes(6, gen, extent=10.0)
    perm = torch.tensor([4, 0, 5, 2, 1, 3])
    pred = gt[perm] + 0.05 * torch.randn(6, 9, generator=gen)
    pred = torch.cat((pred, gt[:2] + torch.tensor([30.0, 30.0, 0, 0, 0, 0, 0, 0, 0])))  # two far-away extra queries
    logits = torch.full((8, 10), -4.0)
    logits[torch.arange(6), labels[perm]] = 3.0
    assigned, ious = hungarian_assign(logits, pred, gt, labels, PCR)
    assert assigned[:6].tolist() == perm.tolist()
    assert assigned[6:].tolist() == [-1, -1]
    assert (ious[:6] > 0.5).all()


def test_hungarian_without_gt_assigns_nothing():
    assigned, ious = hungarian_assign(torch.zeros(5, 10), torch.zeros(5, 9), torch.zeros(0, 9), torch.zeros(0, dtype=torch.long), PCR)
    assert (assigned == -1).all() and (ious == 0).all()


def test_focal_cost_prefers_confident_correct_class():
    logits = torch.tensor([[3.0, -3.0], [-3.0, 3.0]])
    cost = focal_cost(logits, torch.tensor([0, 1]))
    assert cost[0, 0] < cost[1, 0] and cost[1, 1] < cost[0, 1]


def test_focal_losses_match_their_definitions():
    logits = torch.tensor([2.0, -1.0, 0.5])
    targets = torch.tensor([1.0, 0.0, 0.0])
    p = logits.sigmoid()
    expected = torch.stack(
        [-0.25 * (1 - p[0]) ** 2 * p[0].log(), -0.75 * p[1] ** 2 * (1 - p[1]).log(), -0.75 * p[2] ** 2 * (1 - p[2]).log()]
    )
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets), expected)
    pred, target = torch.tensor([0.8, 0.3]), torch.tensor([1.0, 0.5])
    expected = torch.tensor([-(0.2**2) * math.log(0.8), -math.log(0.7) * 0.3**2 * 0.5**4])
    torch.testing.assert_close(gaussian_focal_loss(pred, target), expected)


def test_head_outputs_queries_at_heatmap_peaks():
    torch.manual_seed(0)
    head = small_head().eval()
    preds = head(torch.randn(2, 8, 32, 32))
    assert preds["code"].shape == (2, 20, 10) and preds["cls_logits"].shape == (2, 20, 10)
    assert preds["dense_heatmap"].shape == (2, 10, 32, 32) and preds["query_heatmap_score"].shape == (2, 10, 20)
    heat = local_maxima(preds["dense_heatmap"].sigmoid(), 3, (8, 9)).flatten(1)
    flat = preds["query_labels"] * 1024 + preds["query_index"]
    torch.testing.assert_close(heat.gather(1, flat), heat.topk(20, dim=1).values)


def test_loss_with_and_without_gt_is_finite_and_differentiable():
    torch.manual_seed(0)
    head = small_head().train()
    x = torch.randn(2, 8, 32, 32, requires_grad=True)
    boxes, labels = random_boxes(3, torch.Generator().manual_seed(1), extent=10.0)
    labels[1] = -1  # an "other" category box is ignored
    losses = head.loss(head(x), [boxes, torch.zeros(0, 9)], [labels, torch.zeros(0, dtype=torch.long)])
    assert set(losses) == {"loss_cls", "loss_bbox", "loss_heatmap"}
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    empty = head.loss(head(x), [torch.zeros(0, 9)] * 2, [torch.zeros(0, dtype=torch.long)] * 2)
    assert float(empty["loss_bbox"].detach()) == 0.0 and torch.isfinite(sum(empty.values()))


def test_decode_applies_score_threshold_and_post_center_range():
    torch.manual_seed(0)
    head = small_head(score_threshold=0.05, post_center_range=(-5.0, -5.0, -10.0, 5.0, 5.0, 10.0)).eval()
    with torch.no_grad():
        preds = head(torch.randn(1, 8, 32, 32))
        dets = head.decode(preds)
    probs = (preds["cls_logits"].sigmoid() * preds["query_heatmap_score"].transpose(1, 2))[0]
    score = probs.gather(1, preds["query_labels"][0].view(-1, 1)).squeeze(1)
    boxes = decode_boxes(preds["code"][0], GRID)
    inside = (boxes[:, :2].abs() <= 5.0).all(1) & (boxes[:, 2].abs() <= 10.0)
    expected = (score > 0.05) & inside
    d = dets[0]
    assert len(d) == int(expected.sum()) and d.boxes.shape[1] == 9
    torch.testing.assert_close(d.scores, score[expected].sort(descending=True).values)
