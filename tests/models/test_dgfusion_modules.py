"""DGFusion's learned modules against hand-computed cases and naive loop references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.config import DGFusionConfig
from dgfusion.models.dgfusion.dipm import DifficultyAwarePairMatcher, SampleMatches
from dgfusion.models.dgfusion.gcnet import GlobalContext
from dgfusion.models.dgfusion.ifg import (
    NUM_KEY_SAMPLES,
    InstanceFeatureGenerator,
    Instances,
    instance_features,
    key_sample_points,
    sample_bev,
)
from dgfusion.models.dgfusion.igpe import IGPE, distance_weights
from dgfusion.models.dgfusion.losses import CosineLoss, cosine_pair_loss
from dgfusion.models.dgfusion.pgie import PGIE
from dgfusion.models.heads.centerpoint import CenterPointHead, Proposals, decode_proposals, regression_at_cells
from dgfusion.models.heads.layout import conv2d
from dgfusion.models.heads.peaks import local_max
from dgfusion.models.heads.targets import draw_gaussians, gaussian_radius

GRID = BevGrid(x_min=-4.0, y_min=-3.0, x_max=4.0, y_max=3.0, cell=0.5)  # H = 12, W = 16
H, W = GRID.height, GRID.width


def naive_bilinear(bev: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """Bilinear value of ``bev (C, H, W)`` at metric ``(x, y)``: cell centres at index + 0.5, zeros outside."""
    row, col = (y - GRID.y_min) / GRID.cell - 0.5, (x - GRID.x_min) / GRID.cell - 0.5
    r0, c0 = math.floor(row), math.floor(col)
    out = torch.zeros(bev.shape[0], dtype=bev.dtype)
    for r, wr in ((r0, 1 - (row - r0)), (r0 + 1, row - r0)):
        for c, wc in ((c0, 1 - (col - c0)), (c0 + 1, col - c0)):
            if 0 <= r < bev.shape[1] and 0 <= c < bev.shape[2]:
                out = out + wr * wc * bev[:, r, c]
    return out


def random_instances(n: int, channels: int, samples: int, gen: torch.Generator, margin: float = 1.0) -> Instances:
    """``n`` instances with centres mostly inside the grid (``margin`` metres may fall outside)."""
    x = torch.rand(n, generator=gen) * (GRID.x_max - GRID.x_min + 2 * margin) + GRID.x_min - margin
    y = torch.rand(n, generator=gen) * (GRID.y_max - GRID.y_min + 2 * margin) + GRID.y_min - margin
    boxes = torch.zeros(n, 9)
    boxes[:, 0], boxes[:, 1] = x, y
    boxes[:, 3:6] = 1.0
    return Instances(
        features=torch.randn(n, samples * channels, generator=gen, dtype=torch.float64),
        boxes=boxes.double(),
        scores=torch.ones(n, dtype=torch.float64),
        labels=torch.zeros(n, dtype=torch.int64),
    )


def pairs_record(eip, c_hip, l_hip, lidar: Instances, camera: Instances) -> SampleMatches:
    def t(rows):
        return torch.tensor(rows, dtype=torch.int64).reshape(-1, 2)

    eip, c_hip, l_hip = t(eip), t(c_hip), t(l_hip)
    return SampleMatches(
        eip=eip,
        c_hip=c_hip,
        l_hip=l_hip,
        eip_iou=torch.ones(len(eip)),
        c_hip_similarity=torch.ones(len(c_hip)),
        l_hip_similarity=torch.ones(len(l_hip)),
        lidar_centres=lidar.centres.float(),
        camera_centres=camera.centres.float(),
        lidar_labels=lidar.labels,
        camera_labels=camera.labels,
        lidar_scores=lidar.scores.float(),
        camera_scores=camera.scores.float(),
    )


# --------------------------------------------------------------------------- GCNet


def test_global_context_matches_formula_and_starts_as_identity():
    torch.manual_seed(0)
    gc = GlobalContext(6)
    fc = torch.randn(2, 6, 5, 7)
    assert torch.equal(gc(fc), fc)  # zero-initialised value conv
    torch.nn.init.normal_(gc.value.weight)
    out = gc(fc)
    assert out.shape == fc.shape
    for b in range(2):
        k = torch.einsum("c,chw->hw", gc.key.weight[0, :, 0, 0], fc[b]) + gc.key.bias[0]
        a = torch.softmax(k.flatten(), 0)
        v = torch.einsum("dc,chw->dhw", gc.value.weight[:, :, 0, 0], fc[b]) + gc.value.bias[:, None, None]
        context = (v.flatten(1) * a).sum(1)
        torch.testing.assert_close(out[b], fc[b] + context[:, None, None], rtol=1e-5, atol=1e-5)
    # The camera BEV map is channels-last in the model: same values, same layout out.
    last = gc(fc.contiguous(memory_format=torch.channels_last))
    torch.testing.assert_close(last, out, rtol=1e-6, atol=1e-6)
    assert last.is_contiguous(memory_format=torch.channels_last)


# --------------------------------------------------------------------------- key samples


def test_key_samples_of_rotated_box_by_hand():
    # 90 deg: heading +y, left normal -x.
    box = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]])
    pts = key_sample_points(box, "center_vertices_midpoints")[0]
    expected = [(1, 2), (0, 4), (2, 4), (2, 0), (0, 0), (1, 4), (1, 0), (0, 2), (2, 2)]
    torch.testing.assert_close(pts, torch.tensor(expected, dtype=torch.float32), atol=1e-6, rtol=0)
    # 30 deg, dx = 2, dy = 1: front mid-point c + (cos, sin), left mid-point c + 0.5 (-sin, cos).
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, math.pi / 6]])
    pts = key_sample_points(box, "center_midpoints")[0]
    c, s = math.sqrt(3) / 2, 0.5
    expected = [(0, 0), (c, s), (-c, -s), (-0.5 * s, 0.5 * c), (0.5 * s, -0.5 * c)]
    torch.testing.assert_close(pts, torch.tensor(expected, dtype=torch.float32), atol=1e-6, rtol=0)
    assert key_sample_points(box, "center").shape == (1, 1, 2)
    assert key_sample_points(box, "center_vertices").shape == (1, 5, 2)
    with pytest.raises(ValueError, match="key_samples"):
        key_sample_points(box, "corners")


def test_sample_bev_at_cell_centre_returns_the_cell_and_matches_naive_bilinear():
    gen = torch.Generator().manual_seed(1)
    bev = torch.randn(3, H, W, generator=gen, dtype=torch.float64)
    rows, cols = torch.tensor([0, 5, 11, 7]), torch.tensor([0, 9, 15, 3])
    centres = GRID.to_metric(torch.stack((rows + 0.5, cols + 0.5), dim=1).double())
    torch.testing.assert_close(sample_bev(bev, centres, GRID), bev[:, rows, cols].t())
    xy = torch.stack((torch.rand(20, generator=gen) * 10 - 5, torch.rand(20, generator=gen) * 8 - 4), 1).double()
    expected = torch.stack([naive_bilinear(bev, float(x), float(y)) for x, y in xy])
    torch.testing.assert_close(sample_bev(bev, xy, GRID), expected)


@pytest.mark.parametrize("strategy", sorted(NUM_KEY_SAMPLES))
def test_instance_features_concatenate_key_samples_centre_first(strategy):
    gen = torch.Generator().manual_seed(2)
    bev = torch.randn(4, H, W, generator=gen)
    boxes = torch.tensor([[0.3, -0.4, 0.0, 2.0, 1.0, 1.5, 0.7, 0.0, 0.0], [1.0, 1.0, 0.0, 1.0, 3.0, 1.5, -2.0, 0.0, 0.0]])
    feats = instance_features(bev, boxes, strategy, GRID)
    s = NUM_KEY_SAMPLES[strategy]
    assert feats.shape == (2, s * 4)
    points = key_sample_points(boxes, strategy)
    for k in range(s):
        torch.testing.assert_close(feats[:, 4 * k : 4 * (k + 1)], sample_bev(bev, points[:, k], GRID))


# --------------------------------------------------------------------------- CenterPoint head


def centerpoint_radius_reference(height: float, width: float, overlap: float) -> float:
    """CenterPoint's ``gaussian_radius`` written out with ``math``."""
    b1 = height + width
    r1 = (b1 + math.sqrt(b1**2 - 4 * width * height * (1 - overlap) / (1 + overlap))) / 2
    b2 = 2 * (height + width)
    r2 = (b2 + math.sqrt(b2**2 - 4 * 4 * (1 - overlap) * width * height)) / 2
    a3, b3, c3 = 4 * overlap, -2 * overlap * (height + width), (overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def test_gaussian_radius_and_heatmap_drawing():
    sizes = [(3.0, 8.0), (1.0, 1.0), (20.0, 5.5)]
    got = gaussian_radius(torch.tensor([s[0] for s in sizes]), torch.tensor([s[1] for s in sizes]), 0.1)
    torch.testing.assert_close(got, torch.tensor([centerpoint_radius_reference(h, w, 0.1) for h, w in sizes]))
    heat = draw_gaussians(torch.tensor([4, 5]), torch.tensor([6, 6]), torch.tensor([2, 3]), torch.tensor([0, 0]), 2, H, W)
    assert heat.shape == (2, H, W) and heat[1].abs().sum() == 0
    assert heat[0, 4, 6] == 1.0 and heat[0, 5, 6] == 1.0
    sigma = 7 / 6  # the second object's radius 3
    torch.testing.assert_close(heat[0, 8, 8], torch.tensor(math.exp(-(9 + 4) / (2 * sigma**2))))
    assert heat[0, 9, 6] == 0.0  # outside both windows


def test_centerpoint_heads_shapes_targets_and_decode_roundtrip():
    cfg = DGFusionConfig(proposal_channels=8, proposals_per_task=4)
    head = CenterPointHead(5, cfg, GRID)
    preds = head(torch.randn(2, 5, H, W))
    assert [p["heatmap"].shape[1] for p in preds] == [1, 2, 2, 1, 2, 2]
    assert all(p[name].shape == (2, n, H, W) for p in preds for name, n in (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)))
    gt = [
        torch.tensor([[1.3, -0.8, 0.4, 4.0, 2.0, 1.5, 0.3, 1.0, -0.5], [-2.2, 1.1, -0.2, 0.6, 0.7, 1.8, -2.5, 0.0, 0.2]]),
        torch.tensor([[0.1, 0.1, 0.0, 10.0, 2.5, 3.0, 1.0, 0.0, 0.0], [9.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]]),
    ]
    labels = [torch.tensor([0, 8]), torch.tensor([4, 0])]  # the last box lies outside the map
    targets = head.targets(gt, labels, H, W)
    assert [t.batch.tolist() for t in targets] == [[0], [], [1], [], [], [0]]
    ped = targets[5]
    assert ped.classes.tolist() == [0] and (ped.rows.item(), ped.cols.item()) == (8, 3)  # row 4.1 / 0.5, col 1.8 / 0.5
    expected = [1.8 / 0.5 - 3, 4.1 / 0.5 - 8, -0.2, math.log(0.6), math.log(0.7), math.log(1.8), math.sin(-2.5), math.cos(-2.5), 0.0, 0.2]
    torch.testing.assert_close(ped.boxes[0], torch.tensor(expected))
    # Predictions equal to the targets decode back to the GT boxes with their labels.
    perfect = []
    for t, p in zip(targets, preds):
        d = {"heatmap": torch.where(t.heatmap == 1, 20.0, -20.0)}
        reg = torch.zeros(2, 10, H, W)
        reg[t.batch, :, t.rows, t.cols] = t.boxes
        for name, sl in (("reg", slice(0, 2)), ("height", slice(2, 3)), ("dim", slice(3, 6)), ("rot", slice(6, 8)), ("vel", slice(8, 10))):
            d[name] = reg[:, sl]
        perfect.append(d)
    props = head.decode(perfect, score_threshold=0.7)
    for b, keep in ((0, [0, 1]), (1, [0])):  # proposals come in task order: car, ..., pedestrian
        torch.testing.assert_close(props[b].boxes, gt[b][keep], atol=1e-5, rtol=1e-5)
        assert props[b].labels.tolist() == labels[b][keep].tolist()
        assert bool((props[b].scores > 0.99).all())
    loss_perfect = head.loss(perfect, gt, labels)
    loss_random = head.loss(preds, gt, labels)
    assert 0 <= loss_perfect < 0.1 < loss_random
    loss_random.backward()
    assert head.shared[0].weight.grad.abs().sum() > 0


def test_centerpoint_untrained_scores_fall_below_gamma_and_empty_gt_trains():
    head = CenterPointHead(5, DGFusionConfig(proposal_channels=8, proposals_per_task=4), GRID)
    preds = head(torch.zeros(1, 5, H, W))
    assert all(len(p) == 0 for p in head.decode(preds, 0.7))  # sigmoid(-2.19) = 0.1
    assert [len(p) for p in head.decode(preds, 0.0)] == [6 * 4]
    loss = head.loss(preds, [torch.zeros(0, 9)], [torch.zeros(0, dtype=torch.int64)])
    assert torch.isfinite(loss) and loss > 0
    loss.backward()


def decode_reference(head: CenterPointHead, preds, score_threshold: float):
    """CenterPoint's decoding as loops over tasks and samples: max_pool2d NMS on the sigmoid
    heatmap, top-k over the task's classes and cells, regression read at the peak cells."""
    out = [([], [], []) for _ in range(preds[0]["heatmap"].shape[0])]
    for pred, labels in zip(preds, head.task_labels):
        heat = pred["heatmap"].float().sigmoid()
        b, n, h, w = heat.shape
        heat = heat * (heat == torch.nn.functional.max_pool2d(heat, head.nms_kernel, 1, head.nms_kernel // 2))
        for i in range(b):
            scores, index = heat[i].flatten().topk(min(head.top_k, n * h * w))
            for score, idx in zip(scores.tolist(), index.tolist()):
                if score < score_threshold:
                    continue
                cls, row, col = idx // (h * w), idx % (h * w) // w, idx % w
                r = {name: pred[name][i, :, row, col] for name in ("reg", "height", "dim", "rot", "vel")}
                x, y = GRID.to_metric(torch.tensor([row + r["reg"][1], col + r["reg"][0]])).tolist()
                yaw = math.atan2(r["rot"][0], r["rot"][1])
                box = [x, y, r["height"][0], *r["dim"].clamp(-5, 5).exp().tolist(), yaw, *r["vel"].tolist()]
                out[i][0].append(box), out[i][1].append(score), out[i][2].append(labels[cls])
    return [(torch.tensor(b).reshape(-1, 9), torch.tensor(s), torch.tensor(l, dtype=torch.int64)) for b, s, l in out]


def _assert_same_proposals(got, want):
    assert len(got) == len(want)
    for g, (boxes, scores, labels) in zip(got, want):
        assert g.labels.tolist() == labels.tolist()
        torch.testing.assert_close(g.scores, scores)
        torch.testing.assert_close(g.boxes, boxes, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("top_k, threshold", [(4, 0.0), (7, 0.6), (500, 0.5)])  # 500 > H * W: every cell of a 1-class task
def test_batched_decoding_equals_the_per_task_loop(top_k, threshold):
    gen = torch.Generator().manual_seed(7)
    head = CenterPointHead(5, DGFusionConfig(proposal_channels=8, proposals_per_task=top_k), GRID)
    preds = []
    for n in (1, 2, 2, 1, 2, 2):
        pred = {"heatmap": torch.randn(2, n, H, W, generator=gen) * 2}
        pred.update({name: torch.randn(2, c, H, W, generator=gen) for name, c in (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))})
        preds.append(pred)
    got = head.decode(preds, threshold)
    _assert_same_proposals(got, decode_reference(head, preds, threshold))
    assert all(len(p) > 0 for p in got)


def test_local_max_equals_max_pool():
    gen = torch.Generator().manual_seed(8)
    heat = torch.randint(0, 4, (2, 3, 9, 11), generator=gen).float()  # many ties
    heat[0, 0, 0, 0] = float("-inf")
    for kernel in (1, 3, 5):
        want = torch.nn.functional.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
        assert torch.equal(local_max(heat, kernel), want)


def _random_batch_norms(module: torch.nn.Module, gen: torch.Generator) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=gen))
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen))


@pytest.mark.parametrize("convs", [1, 2, 3])
def test_regression_at_the_peaks_equals_the_dense_maps(convs):
    """Eval mode: ``dense_regression=False`` evaluates the branches at the top-k cells only; the
    proposals equal those from the dense maps, also at the map's corners and edges (zero padding)."""
    gen = torch.Generator().manual_seed(convs)
    torch.manual_seed(convs)
    cfg = DGFusionConfig(proposal_channels=6, proposals_per_task=5, proposal_head_convs=convs)
    head = CenterPointHead(5, cfg, GRID)
    _random_batch_norms(head, gen)
    head.eval()
    bev = torch.randn(2, 5, H, W, generator=gen)
    with torch.no_grad():
        dense, sparse = head(bev), head(bev, dense_regression=False)
    assert set(sparse[0]) == {"heatmap", "shared"}
    _assert_same_proposals(head.decode(sparse, 0.0), decode_reference(head, dense, 0.0))
    for d, s in zip(dense, sparse):
        torch.testing.assert_close(s["heatmap"], d["heatmap"])
        border = torch.full_like(d["heatmap"], -9.0)  # peaks on the border: windows reach outside the map
        for r, c in ((0, 0), (0, W - 1), (H - 1, 0), (H - 1, W - 1), (0, 7), (5, W - 1), (1, 1)):
            border[:, :, r, c] = 1.0 + r / 10 + c / 1000 + torch.arange(border.shape[1]) / 20  # no tied sigmoids
        d["heatmap"] = s["heatmap"] = border
    # The early exit when the best score is below the threshold: at the best score exactly
    # one proposal passes, just above it none (the reference decodes everything).
    best = float(torch.sigmoid(border).max())
    for threshold in (0.0, 0.99, best, float(np.nextafter(np.float32(best), np.float32(2)))):
        got, want = head.decode(sparse, threshold), decode_reference(head, dense, threshold)
        _assert_same_proposals(got, want)
        if threshold == best:
            assert sum(len(p) for p in got) >= 1
    head.train()
    if convs > 1:  # training-mode BatchNorm needs the dense maps
        with pytest.raises(ValueError, match="eval-mode BatchNorm"):
            head.decode(sparse, 0.0)


def test_heads_decoded_together_equal_each_alone():
    torch.manual_seed(9)
    cfg = DGFusionConfig(proposal_channels=8, proposals_per_task=6, proposal_shared_kernel=1)
    lidar_head, camera_head = CenterPointHead(5, cfg, GRID).eval(), CenterPointHead(3, cfg, GRID).eval()
    assert lidar_head.shared[0].kernel_size == (1, 1)
    fc = torch.randn(2, 3, H, W).contiguous(memory_format=torch.channels_last)  # as the camera encoder gives it
    with torch.no_grad():
        lp, cp = lidar_head(torch.randn(2, 5, H, W), dense_regression=False), camera_head(fc, dense_regression=False)
        lidar, camera = decode_proposals([lidar_head, camera_head], [lp, cp], 0.05)
        for got, head, preds in ((lidar, lidar_head, lp), (camera, camera_head, cp)):
            want = head.decode(preds, 0.05)
            assert [len(p) for p in got] == [len(p) for p in want] and len(got[0]) > 0
            for g, w in zip(got, want):
                assert torch.equal(g.labels, w.labels) and torch.equal(g.scores, w.scores)
                torch.testing.assert_close(g.boxes, w.boxes)
        other = CenterPointHead(5, DGFusionConfig(proposal_channels=8, proposals_per_task=3), GRID).eval()
        with pytest.raises(ValueError, match="decode_proposals"):
            decode_proposals([lidar_head, other], [lp, lp], 0.0)
        rows = torch.zeros(1, 2, 6, 1, dtype=torch.int64)
        with pytest.raises(ValueError, match="regression_at_cells"):
            regression_at_cells([lidar_head, camera_head], [lp[0]["shared"], torch.zeros(1, 4, H, W)], rows, rows)
    with pytest.raises(ValueError, match="proposal_shared_kernel"):
        DGFusionConfig(proposal_shared_kernel=2)


def test_ifg_eval_decodes_the_proposals_of_its_dense_heads():
    torch.manual_seed(11)
    cfg = DGFusionConfig(gamma=0.05, proposal_channels=8, proposals_per_task=3)  # CenterPoint's two convs per branch
    ifg = InstanceFeatureGenerator(6, 4, cfg, GRID).eval()
    fl, fc = torch.randn(2, 6, H, W), torch.randn(2, 4, H, W)
    with torch.no_grad():
        out = ifg(fl, fc)
        lidar = decode_reference(ifg.lidar_head, ifg.lidar_head(fl), 0.05)
        camera = decode_reference(ifg.camera_head, ifg.camera_head(ifg.context(fc)), 0.05)
    assert "reg" not in out.lidar_preds[0] and "reg" not in out.camera_preds[0]
    for got, want in ((out.lidar, lidar), (out.camera, camera)):
        assert len(got[0]) > 0
        _assert_same_proposals([Proposals(i.boxes, i.scores, i.labels) for i in got], want)


def test_convs_follow_the_input_layout():
    gen = torch.Generator().manual_seed(10)
    for kernel, padding in ((1, 0), (3, 1)):
        x = torch.randn(2, 6, 5, 7, generator=gen)
        weight, bias = torch.randn(4, 6, kernel, kernel, generator=gen), torch.randn(4, generator=gen)
        for b in (bias, None):
            want = torch.nn.functional.conv2d(x, weight, b, padding=padding)
            for layout in (torch.contiguous_format, torch.channels_last):
                got = conv2d(x.contiguous(memory_format=layout), weight, b, padding)
                torch.testing.assert_close(got, want)
                assert got.is_contiguous(memory_format=layout)  # the input's layout is kept


def test_ifg_shapes_and_gamma_filter():
    cfg = DGFusionConfig(gamma=0.0, proposal_channels=8, proposals_per_task=3, key_samples="center_midpoints")
    ifg = InstanceFeatureGenerator(6, 4, cfg, GRID)
    out = ifg(torch.randn(2, 6, H, W), torch.randn(2, 4, H, W))
    assert out.camera_context.shape == (2, 4, H, W)
    assert [i.features.shape for i in out.lidar] == [(18, 30)] * 2
    assert [i.features.shape for i in out.camera] == [(18, 20)] * 2
    assert all(i.boxes.shape == (18, 9) and not i.boxes.requires_grad for i in out.lidar + out.camera)
    ifg.gamma = 1.0
    out = ifg(torch.randn(1, 6, H, W), torch.randn(1, 4, H, W))
    assert len(out.lidar[0]) == 0 and out.lidar[0].features.shape == (0, 30)


# --------------------------------------------------------------------------- PGIE


def naive_pgie(fc, lidar, camera, eip, c_hip, squeeze):
    """Algorithm 1 with explicit loops (one sample)."""
    enhanced = fc.clone()
    pairs = [(l, c) for l, c in eip] + [(l, c) for c, l in c_hip]
    for l, c in pairs:
        x, y = (float(v) for v in camera.boxes[c, :2])
        gs = naive_bilinear(fc, x, y)
        value = gs * squeeze(lidar.features[l])
        row, col = math.floor((y - GRID.y_min) / GRID.cell), math.floor((x - GRID.x_min) / GRID.cell)
        if 0 <= row < H and 0 <= col < W:
            enhanced[:, row, col] = enhanced[:, row, col] + value
    return enhanced


def test_pgie_matches_naive_algorithm_1_and_is_differentiable():
    gen = torch.Generator().manual_seed(3)
    torch.manual_seed(3)
    pgie = PGIE(lidar_width=2 * 5, camera_channels=4, grid=GRID).double()
    fc = torch.randn(2, 4, H, W, generator=gen, dtype=torch.float64, requires_grad=True)
    lidar = [random_instances(5, 5, 2, gen), random_instances(3, 5, 2, gen)]
    camera = [random_instances(6, 4, 2, gen), random_instances(2, 4, 2, gen)]
    camera[0].boxes[0, :2] = torch.tensor([1.25, 0.75])  # two pairs on one cell accumulate
    camera[0].boxes[1, :2] = torch.tensor([1.4, 0.9])
    camera[0].boxes[2, :2] = torch.tensor([9.0, 0.0])  # outside the map: skipped
    pairs = [([[0, 0], [2, 1], [4, 2]], [[3, 0], [5, 2]], [[1, 1]]), ([], [], [])]
    matches = [pairs_record(*p, li, ci) for p, li, ci in zip(pairs, lidar, camera)]
    out = pgie(fc, lidar, camera, matches)
    expected = torch.stack(
        [naive_pgie(fc[b], lidar[b], camera[b], pairs[b][0], pairs[b][1], pgie.point_squeeze) for b in range(2)]
    )
    torch.testing.assert_close(out.camera_bev, expected)
    torch.testing.assert_close(out.camera_bev[1], fc[1])
    assert out.eip_lidar.shape == (3, 4) and out.eip_camera.shape == (3, 4)
    torch.testing.assert_close(out.eip_camera, camera[0].features[[0, 1, 2], :4])
    # Gradients equal those of the loop (autograd through explicit indexing).
    upstream = torch.randn(expected.shape, generator=gen, dtype=torch.float64)
    params = (fc, pgie.point_squeeze.weight)
    got = torch.autograd.grad((out.camera_bev * upstream).sum(), params)
    want = torch.autograd.grad((expected * upstream).sum(), params)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    assert got[1].abs().sum() > 0


def test_pgie_without_pairs_keeps_the_map_and_the_graph():
    pgie = PGIE(lidar_width=10, camera_channels=4, grid=GRID)
    fc = torch.randn(1, 4, H, W)
    gen = torch.Generator().manual_seed(4)
    li, ci = random_instances(0, 5, 2, gen), random_instances(0, 4, 2, gen)
    li, ci = (Instances(i.features.float(), i.boxes.float(), i.scores.float(), i.labels) for i in (li, ci))
    out = pgie(fc, [li], [ci], [pairs_record([], [], [], li, ci)])
    assert torch.equal(out.camera_bev, fc) and out.eip_lidar.shape == (0, 4)
    with torch.no_grad():  # nothing to add and no graph to keep: the map itself, no copy
        assert pgie(fc, [li], [ci], [pairs_record([], [], [], li, ci)]).camera_bev is fc
    out.camera_bev.sum().backward()  # Point_Squeeze is in the graph (zero gradient): DDP sees it used
    assert pgie.point_squeeze.weight.grad is not None


# --------------------------------------------------------------------------- IGPE


def naive_igpe(fl, lidar, camera, l_hip, excitation):
    """Algorithm 2 with explicit loops (one sample)."""
    c_l = fl.shape[0]
    excited = [excitation(camera.features[c]) for _, c in l_hip]
    dist = [torch.linalg.vector_norm(lidar.features[l, :c_l] - e) for (l, _), e in zip(l_hip, excited)]
    enhanced = fl.clone()
    if not l_hip:
        return enhanced
    lo, hi = min(dist), max(dist)
    for (l, _), e, d in zip(l_hip, excited, dist):
        w = 1.0 if hi == lo else 1 - (d - lo) / (hi - lo)
        x, y = (float(v) for v in lidar.boxes[l, :2])
        r0, c0 = math.floor((y - GRID.y_min) / GRID.cell), math.floor((x - GRID.x_min) / GRID.cell)
        for r, c in ((r0, c0), (r0 + 1, c0), (r0, c0 + 1), (r0 + 1, c0 + 1)):
            if 0 <= r < H and 0 <= c < W:
                enhanced[:, r, c] = enhanced[:, r, c] + w * e
    return enhanced


def test_distance_weights():
    torch.testing.assert_close(distance_weights(torch.tensor([1.0, 3.0, 2.0])), torch.tensor([1.0, 0.0, 0.5]))
    assert torch.equal(distance_weights(torch.tensor([2.0, 2.0])), torch.ones(2))
    assert distance_weights(torch.zeros(0)).shape == (0,)


def test_igpe_matches_naive_algorithm_2_and_is_differentiable():
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    igpe = IGPE(camera_width=2 * 4, lidar_channels=5, grid=GRID).double()
    fl = torch.randn(3, 5, H, W, generator=gen, dtype=torch.float64, requires_grad=True)
    lidar = [random_instances(5, 5, 2, gen) for _ in range(3)]
    camera = [random_instances(4, 4, 2, gen) for _ in range(3)]
    lidar[0].boxes[0, :2] = torch.tensor([3.9, 2.9])  # three of the four cells outside
    lidar[0].boxes[1, :2] = torch.tensor([-4.2, 0.0])  # r0 inside, c0 = -1 outside
    l_hips = [[[0, 1], [1, 0], [3, 3], [4, 1]], [[2, 2]], []]  # the single pair has min == max: w = 1
    matches = [pairs_record([[0, 0]], [], p, li, ci) for p, li, ci in zip(l_hips, lidar, camera)]
    out = igpe(fl, lidar, camera, matches)
    expected = torch.stack([naive_igpe(fl[b], lidar[b], camera[b], l_hips[b], igpe.point_excitation) for b in range(3)])
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(out[2], fl[2])
    # Gradients (through the Rust backward, the distances and the weights) equal the loop's.
    upstream = torch.randn(expected.shape, generator=gen, dtype=torch.float64)
    params = (fl, igpe.point_excitation.weight, igpe.point_excitation.bias)
    got = torch.autograd.grad((out * upstream).sum(), params)
    want = torch.autograd.grad((expected * upstream).sum(), params)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    assert got[1].abs().sum() > 0


def test_igpe_without_pairs_keeps_the_map_and_the_graph():
    igpe = IGPE(camera_width=8, lidar_channels=5, grid=GRID)
    fl = torch.randn(2, 5, H, W)
    gen = torch.Generator().manual_seed(6)
    li, ci = random_instances(3, 5, 2, gen), random_instances(0, 4, 2, gen)
    li, ci = (Instances(i.features.float(), i.boxes.float(), i.scores.float(), i.labels) for i in (li, ci))
    out = igpe(fl, [li, li], [ci, ci], [pairs_record([], [], [], li, ci)] * 2)
    assert torch.equal(out, fl)
    with torch.no_grad():
        assert igpe(fl, [li, li], [ci, ci], [pairs_record([], [], [], li, ci)] * 2) is fl
    out.sum().backward()  # Point_Excitation is in the graph (zero gradient): DDP sees it used
    assert igpe.point_excitation.weight.grad is not None


# --------------------------------------------------------------------------- losses


def test_cosine_loss_and_historical_maximum():
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    b = torch.tensor([[0.0, 2.0], [2.0, 2.0]])
    torch.testing.assert_close(cosine_pair_loss(a, b), torch.tensor(0.5))  # (1 - 0 + 1 - 1) / 2
    loss = CosineLoss().train()
    empty = torch.zeros(0, 2)
    assert loss(empty, empty) == 0.0  # starts at 0
    assert loss(a, b) == 0.5
    assert loss(a, a) < 1e-6  # lower than the maximum: the maximum stays
    out = loss(empty, empty)
    assert out == 0.5 and not out.requires_grad
    assert "historical_max" in loss.state_dict() and loss.state_dict()["historical_max"] == 0.5
    loss.eval()
    loss(a, -a)  # 2.0, but evaluation does not update the maximum
    assert loss.historical_max == 0.5
    restored = CosineLoss()
    restored.load_state_dict(loss.state_dict())
    assert restored.historical_max == 0.5
    with pytest.raises(ValueError, match="cosine_pair_loss"):
        cosine_pair_loss(a, b[:, :1])


# --------------------------------------------------------------------------- DIPM wrapper


def test_dipm_wrapper_matches_boxes_with_different_feature_widths():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0, 0.0, 0.0], [3.0, 3.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    lidar = Instances(torch.randn(2, 15), boxes, torch.ones(2), torch.tensor([0, 0]))
    far = boxes.clone()
    far[:, :2] += 10.0
    camera = Instances(torch.randn(3, 10), torch.cat((boxes[:1], far)), torch.ones(3), torch.tensor([0, 0, 0]))
    m = DifficultyAwarePairMatcher(eta=0.7, grouping="cbgs")(lidar, camera)
    assert m.eip.tolist() == [[0, 0]]
    assert m.l_hip.tolist() == [[1, 0]] and m.c_hip.tolist() == [[1, 0], [2, 0]]
    assert m.eip.dtype == torch.int64 and m.lidar_centres.shape == (2, 2)
    m = DifficultyAwarePairMatcher(eta=0.7, grouping=(0,) * 10)(lidar, camera)
    assert m.eip.tolist() == [[0, 0]]


def _cosine_ddp_worker(rank: int, port: int, out: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        loss = CosineLoss().train()
        a = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
        b = torch.tensor([[0.0, 2.0], [2.0, 2.0]])
        empty = torch.zeros(0, 2)
        first = loss(empty, empty) if rank == 0 else loss(a, b)  # only rank 1 has EIP: 0.5
        after_first = loss.historical_max.clone()
        second = loss(a, a) if rank == 0 else loss(empty, empty)  # rank 0: ~0, below the maximum
        torch.save({"first": first, "after_first": after_first, "second": second, "final": loss.historical_max}, f"{out}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_historical_max_is_max_reduced_across_ranks(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_cosine_ddp_worker, args=(port, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0["after_first"] == r1["after_first"] == 0.5
    assert r0["first"] == 0.5  # rank 0 had no EIP: it uses the reduced maximum
    assert r0["second"] < 1e-6 and r1["second"] == 0.5
    assert r0["final"] == r1["final"] == 0.5
