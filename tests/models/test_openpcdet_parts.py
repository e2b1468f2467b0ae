"""The OpenPCDet-layout parts of ``bevfusion_paper``: Swin-T (against timm's, and its weight loader),
GeneralizedLSSFPN, the border rule of the query NMS, 1x1-conv up-sampling, VoxelResBackBone8x."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from dgfusion.config import openpcdet_bev_backbone, openpcdet_lidar
from dgfusion.models.bev_backbone import SECONDFPN
from dgfusion.models.camera.fpn import GeneralizedLSSFPN
from dgfusion.models.camera.swin import (
    SwinTransformer,
    load_swin_weights,
    relative_position_index,
    timm_to_ours,
    unfold_order,
)
from dgfusion.models.config import OWN_BACKBONES
from dgfusion.models.heads.peaks import local_maxima


@pytest.fixture(scope="module")
def swin():
    torch.manual_seed(0)
    return SwinTransformer(OWN_BACKBONES["swin_t"], (1, 2, 3)).eval()


@pytest.fixture(scope="module")
def timm_swin():
    timm = pytest.importorskip("timm")
    torch.manual_seed(1)
    return timm.create_model("swin_tiny_patch4_window7_224", pretrained=False).eval()


def test_relative_position_index_is_mmdetections():
    """mmdetection: ``seq = 13 * row + col`` per window cell, ``index = (seq + seq^T).flip(1)``."""
    w = 7
    seq = (torch.arange(0, (2 * w - 1) * w, 2 * w - 1)[:, None] + torch.arange(w)[None, :]).reshape(1, -1)
    torch.testing.assert_close(relative_position_index(w), (seq + seq.T).flip(1))


def test_unfold_order_matches_nn_unfold():
    """A linear layer on the original Swin concatenation [x(0,0), x(1,0), x(0,1), x(1,1)] equals the reordered one on nn.Unfold's."""
    c = 3
    x = torch.randn(1, c, 2, 2)
    swin_cat = torch.cat([x[0, :, 0, 0], x[0, :, 1, 0], x[0, :, 0, 1], x[0, :, 1, 1]])
    unfolded = F.unfold(x, 2, stride=2)[0, :, 0]
    w = torch.randn(5, 4 * c)
    torch.testing.assert_close(unfold_order(w, 1) @ unfolded, w @ swin_cat)


def test_swin_equals_timm_with_timms_weights(swin, timm_swin):
    """Levels 1 and 2 on 224 x 224. Level 3 (7 x 7) differs by design: timm drops the shift where a
    map is no larger than a window, mmdetection (and OpenPCDet, which scripts/openpcdet_parity.py
    compares with) keeps it."""
    ours = SwinTransformer(OWN_BACKBONES["swin_t"], (1, 2, 3)).eval()
    mapped, skipped = timm_to_ours(timm_swin.state_dict(), ours)
    missing, unexpected = ours.load_state_dict(mapped, strict=False)
    assert not unexpected and sorted(missing) == ["norm1.bias", "norm1.weight", "norm2.bias", "norm2.weight"]
    assert all(k.startswith("head.") or k.endswith(("relative_position_index", "attn_mask")) for k in skipped)
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        feats = ours(x)
        t = timm_swin.patch_embed(x)
        stages = []
        for layer in timm_swin.layers:
            t = layer(t)
            stages.append(t)  # (B, H, W, C), after timm's patch merging at the start of the next layer
    for level, i in enumerate((1, 2)):
        norm = getattr(ours, f"norm{i}")
        expected = F.layer_norm(stages[i], norm.normalized_shape, norm.weight, norm.bias).permute(0, 3, 1, 2)
        torch.testing.assert_close(feats[level], expected, rtol=1e-4, atol=1e-4)
    assert [f.shape[1] for f in feats] == ours.channels == [192, 384, 768] and ours.reductions == [8, 16, 32]


def test_swin_pads_to_whole_windows(swin):
    with torch.no_grad():
        feats = swin(torch.randn(2, 3, 64, 96))  # 16 x 24 patches: not whole 7 x 7 windows
    assert [tuple(f.shape) for f in feats] == [(2, 192, 8, 12), (2, 384, 4, 6), (2, 768, 2, 3)]
    assert all(torch.isfinite(f).all() for f in feats)


def test_loader_reads_mmdetection_and_timm_files(tmp_path, swin, timm_swin):
    ours = swin.state_dict()
    mmdet = {f"backbone.{k}": torch.randn_like(v) for k, v in ours.items()}
    mmdet["neck.lateral_convs.0.conv.weight"] = torch.zeros(1)
    torch.save({"state_dict": mmdet, "meta": {"epoch": 1}}, tmp_path / "nuimages.pth")
    model = SwinTransformer(OWN_BACKBONES["swin_t"], (1, 2, 3))
    report = load_swin_weights(model, tmp_path / "nuimages.pth")
    assert report.layout == "mmdetection" and report.missing == [] and report.skipped == ["neck.lateral_convs.0.conv.weight"]
    assert len(report.loaded) == len(ours)
    torch.testing.assert_close(model.stages[2].blocks[3].attn.w_msa.qkv.weight, mmdet["backbone.stages.2.blocks.3.attn.w_msa.qkv.weight"])
    assert "mmdetection layout" in report.summary()

    torch.save(timm_swin.state_dict(), tmp_path / "timm.pth")
    report = load_swin_weights(model, tmp_path / "timm.pth")
    assert report.layout == "timm" and sorted(report.missing) == ["norm1.bias", "norm1.weight", "norm2.bias", "norm2.weight"]
    merged = timm_swin.state_dict()["layers.1.downsample.reduction.weight"]
    torch.testing.assert_close(model.stages[0].downsample.reduction.weight, unfold_order(merged, 1))


def test_loader_errors_name_file_and_key(tmp_path, swin):
    bad = {"backbone.patch_embed.projection.weight": torch.zeros(96, 3, 7, 7)}
    torch.save(bad, tmp_path / "wrong.pth")
    model = SwinTransformer(OWN_BACKBONES["swin_t"], (3,))
    with pytest.raises(ValueError, match=r"wrong.pth: key 'patch_embed.projection.weight' has shape \(96, 3, 7, 7\)"):
        load_swin_weights(model, tmp_path / "wrong.pth")
    torch.save({"backbone.fc.weight": torch.zeros(2)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="other.pth: no key fits the Swin backbone"):
        load_swin_weights(model, tmp_path / "other.pth")
    (tmp_path / "cut.pth").write_bytes((tmp_path / "wrong.pth").read_bytes()[:64])
    with pytest.raises(ValueError, match="cut.pth: not a readable weights file"):
        load_swin_weights(model, tmp_path / "cut.pth")
    with pytest.raises(FileNotFoundError, match="camera.pretrained_path"):
        load_swin_weights(model, tmp_path / "absent.pth")


def test_generalized_lss_fpn_concatenates_the_bilinear_top_down_path():
    torch.manual_seed(0)
    neck = GeneralizedLSSFPN([4, 6, 8], 5, 0).eval()
    feats = [torch.randn(1, 4, 8, 12), torch.randn(1, 6, 4, 6), torch.randn(1, 8, 2, 3)]
    up = lambda x, ref: F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)  # noqa: E731
    level1 = neck.fpn_convs[1](neck.lateral_convs[1](torch.cat((feats[1], up(feats[2], feats[1])), 1)))
    level0 = neck.fpn_convs[0](neck.lateral_convs[0](torch.cat((feats[0], up(level1, feats[0])), 1)))
    torch.testing.assert_close(neck(feats), level0)
    assert neck.lateral_convs[0][0].in_channels == 4 + 5 and neck.lateral_convs[1][0].in_channels == 6 + 8


def test_border_cells_never_become_queries_unless_exempt():
    heat = torch.rand(1, 10, 6, 6) * 0.5
    heat[:, :, 0, 0] = 1.0  # a corner peak of every class
    heat[:, :, 3, 3] = 0.9
    out = local_maxima(heat, 3, (8, 9), suppress_border=True)
    assert (out[0, :8, 0, 0] == 0).all() and (out[0, 8:, 0, 0] == 1.0).all()
    assert (out[0, :, 3, 3] == 0.9).all()
    assert (out[0, :8, 0] == 0).all() and (out[0, :8, :, -1] == 0).all()
    padded = local_maxima(heat, 3, (8, 9))
    assert (padded[0, :, 0, 0] == 1.0).all()


def test_stride_one_upsampling_is_a_conv_for_no_stride():
    cfg = openpcdet_bev_backbone()
    neck = SECONDFPN(cfg)
    assert isinstance(neck.deblocks[0][0], torch.nn.Conv2d) and neck.deblocks[0][0].weight.shape == (256, 128, 1, 1)
    assert isinstance(neck.deblocks[1][0], torch.nn.ConvTranspose2d)


def test_voxelres_layout_and_output_grid():
    pytest.importorskip("spconv")
    from dgfusion.models.lidar import build_lidar_encoder

    cfg = openpcdet_lidar()
    enc = build_lidar_encoder(cfg, (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.075, 0.075, 0.2)).eval()
    assert enc.sparse_shape == [41, 1440, 1440]
    assert [len(s) for s in enc.stages] == [2, 3, 3, 3]
    assert [s[0].conv.stride for s in enc.stages[1:]] == [[2, 2, 2]] * 3
    assert [s[0].conv.padding[0] for s in enc.stages[1:]] == [1, 1, 0]
    coords = torch.tensor([[0, 20, 700, 700], [0, 3, 10, 1400]], dtype=torch.int32)
    voxels = torch.randn(2, 10, 5)
    with torch.no_grad():
        out = enc(voxels, coords, torch.tensor([10, 3]), 1)
    assert out.shape == (1, 256, 180, 180)


def test_camera_pretrained_path_builds_our_swin_with_the_files_weights(tmp_path, swin, caplog):
    import logging

    from dgfusion.models.camera.backbone import build_image_backbone
    from dgfusion.models.config import CameraEncoderConfig

    CameraEncoderConfig(backbone="swin_t")  # our name passes the backbone check
    torch.save({f"backbone.{k}": v for k, v in swin.state_dict().items()}, tmp_path / "swint-nuimages-pretrained.pth")
    with caplog.at_level(logging.INFO, logger="dgfusion"):
        net = build_image_backbone("swin_t", (1, 2, 3), (64, 96), str(tmp_path / "swint-nuimages-pretrained.pth"), {"drop_path_rate": 0.2})
    assert net.load_report.layout == "mmdetection" and not net.load_report.missing
    assert "tensors loaded" in caplog.text
    torch.testing.assert_close(net.norm3.weight, swin.norm3.weight)
    with pytest.raises(ValueError, match="backbone_kwargs"):
        build_image_backbone("swin_t", (1, 2, 3), (64, 96), None, {"window_size": 12})


def test_paper_config_evaluates_images_at_openpcdets_resize():
    from dgfusion.config import bevfusion_paper, bevfusion_small
    from dgfusion.data.augment import sample_image_augmentation

    params = sample_image_augmentation((1600, 900), (256, 704), bevfusion_paper().data.augment, None)
    assert params["resize_wh"] == (768, 432) and params["crop_xy"] == ((768 - 704) // 2, 432 - 256)  # factor 0.48
    small = bevfusion_small().data.augment
    assert small.image_test_resize is None  # the small configs keep the range's mean
