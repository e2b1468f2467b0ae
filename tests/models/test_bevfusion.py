"""The BEVFusion detector end to end: stage shapes, training, zero-GT samples, eval output, configs."""

from __future__ import annotations

import pytest
import torch
from model_toys import make_batch, make_sample

from dgfusion.config import DetectorConfig, bevfusion_paper, bevfusion_small, check_detector_config, from_dict, merge, to_dict
from dgfusion.conventions import BevGrid
from dgfusion.models import BEVFusion, build_detector
from dgfusion.structures import Detections, collate


def tiny_config() -> DetectorConfig:
    """``bevfusion_small`` on a 64 x 64 grid (51.2 m square) with 32 x 88 images, for quick training tests."""
    r = 25.6
    return merge(
        bevfusion_small(),
        {
            "voxel": {"point_cloud_range": [-r, -r, -5.0, r, r, 3.0]},
            "camera": {"xbound": [-r, r, 0.8], "ybound": [-r, r, 0.8]},
            "data": {"image_size": [32, 88]},
            "head": {"num_proposals": 32},
        },
    )


def test_stage_shapes_of_bevfusion_small():
    torch.manual_seed(0)
    cfg = bevfusion_small()
    model = build_detector(cfg)
    assert isinstance(model, BEVFusion)
    assert model.bev_grid == BevGrid(-51.2, -51.2, 51.2, 51.2, 0.8)
    batch = make_batch(cfg, batch_size=1, num_boxes=3)
    with torch.no_grad():
        f_l = model.extract_lidar(batch)
        f_c = model.extract_camera(batch)
        assert f_l.shape == (1, cfg.lidar.out_channels, 128, 128)
        assert f_c.shape == (1, cfg.camera.out_channels, 128, 128)
        e_l, e_c, aux = model.enhance(f_l, f_c, batch)
        assert e_l is f_l and e_c is f_c and aux == {}
        fused = model.fuse(f_l, f_c)
        assert fused.shape == (1, cfg.fuser.out_channels, 128, 128)
        bev = model.bev_backbone(fused)
        assert bev.shape == (1, sum(cfg.backbone.num_upsample_filters), 128, 128)
        preds = model.head(bev)
    assert preds["code"].shape == (1, cfg.head.num_proposals, 10)


@pytest.mark.slow
def test_overfitting_a_tiny_batch_lowers_the_loss_and_finds_the_boxes():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = build_detector(cfg).train()
    batch = make_batch(cfg, batch_size=1, num_boxes=4, background=800, per_box=80)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    totals = []
    for _ in range(40):
        losses = model(batch)
        assert set(losses) == {"loss_cls", "loss_bbox", "loss_heatmap"}
        total = sum(losses.values())
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        totals.append(float(total.detach()))
    assert sum(totals[-3:]) < 0.1 * sum(totals[:3]), totals
    model.eval()
    with torch.no_grad():
        dets = model(batch)[0]
    gt, labels = batch.gt_boxes[0], batch.gt_labels[0]
    top = dets.scores > 0.2
    dist = torch.cdist(gt[:, :2], dets.boxes[top, :2])
    same = labels.view(-1, 1) == dets.labels[top].view(1, -1)
    assert ((dist < 1.0) & same).any(dim=1).all(), (gt, dets)


def test_a_sample_without_gt_boxes_trains():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = build_detector(cfg).train()
    empty = make_sample(cfg, num_boxes=0, seed=1)
    assert empty.gt_boxes.shape == (0, 9)
    for batch in (collate([make_sample(cfg, num_boxes=2, seed=0), empty]), collate([empty])):
        losses = model(batch)
        total = sum(losses.values())
        assert torch.isfinite(total)
        model.zero_grad()
        total.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)


def test_eval_mode_returns_detections_with_9_dim_boxes():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = build_detector(cfg).eval()
    with torch.no_grad():
        dets = model(make_batch(cfg, batch_size=2, num_boxes=2))
    assert isinstance(dets, list) and len(dets) == 2
    for d in dets:
        assert isinstance(d, Detections)
        assert d.boxes.shape == (len(d), 9) and d.scores.shape == (len(d),)
        assert d.labels.dtype == torch.int64 and ((d.labels >= 0) & (d.labels < 10)).all()
        assert (d.boxes[:, 3:6] > 0).all() and (d.scores[:-1] >= d.scores[1:]).all()


def test_named_configs_are_consistent_and_round_trip():
    for make in (bevfusion_paper, bevfusion_small):
        cfg = make()
        check_detector_config(cfg)
        assert from_dict(DetectorConfig, to_dict(cfg)) == cfg


def test_paper_config_carries_the_papers_values():
    cfg = bevfusion_paper()
    assert cfg.voxel.voxel_size == (0.075, 0.075, 0.2)
    assert cfg.voxel.point_cloud_range == (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    assert cfg.lidar.type == "voxelres" and cfg.lidar.out_channels == 256
    assert cfg.camera.backbone == "swin_t" and cfg.camera.out_channels == 80 and cfg.camera.layout == "openpcdet"
    assert cfg.camera.xbound == cfg.camera.ybound == (-54.0, 54.0, 0.3)
    assert cfg.camera.zbound == (-10.0, 10.0, 20.0) and cfg.camera.depth_bins == (1.0, 60.0, 0.5)
    assert tuple(cfg.data.image_size) == (256, 704)
    assert cfg.fuser.out_channels == 256 and cfg.head.num_proposals == 200


@pytest.mark.parametrize(
    ("override", "keys"),
    [
        ({"camera": {"xbound": [-54.0, 54.0, 0.4]}}, "camera.xbound"),
        ({"camera": {"downsample": 1}}, "camera.downsample"),
        ({"lidar": {"out_channels": 128}}, "lidar.out_channels"),
        ({"voxel": {"voxel_size": [0.075, 0.075, 0.4]}, "lidar": {"type": "pillars"}}, "voxel.voxel_size[2]"),
        ({"data": {"image_size": [250, 704]}}, "data.image_size"),
        ({"head": {"num_heads": 7}}, "head.num_heads"),
        ({"backbone": {"upsample_strides": [1, 4]}}, "backbone.upsample_strides"),
    ],
)
def test_inconsistent_configs_name_the_keys(override, keys):
    cfg = merge(bevfusion_paper(), override)
    with pytest.raises(ValueError, match=keys.replace("[", r"\[").replace("]", r"\]")):
        check_detector_config(cfg)
    with pytest.raises(ValueError, match="config"):
        BEVFusion(cfg.model)


def test_detectors_take_the_model_parts_and_the_whole_config_too():
    cfg = tiny_config()
    torch.manual_seed(0)
    from_parts = build_detector(cfg.model)
    torch.manual_seed(0)
    from_whole = build_detector(cfg)
    torch.manual_seed(0)
    direct = BEVFusion(cfg)  # as before the detectors took only their parts
    assert from_parts.cfg == from_whole.cfg == direct.cfg == cfg.model
    for other in (from_whole, direct):
        assert all(torch.equal(a, b) for a, b in zip(from_parts.state_dict().values(), other.state_dict().values()))
    with pytest.raises(TypeError, match="ModelConfig"):
        BEVFusion(cfg.data)
