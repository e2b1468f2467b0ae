"""LiDAR encoders: the table of encoder names, pillar decorations and scatter, encoder shapes, the spconv VoxelNet."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest
import torch
from model_toys import make_batch, voxelize_reference

from dgfusion.config import bevfusion_small
from dgfusion.models.config import LidarEncoderConfig, compressed_height
from dgfusion.models.lidar import LIDAR_ENCODERS, build_lidar_encoder
from dgfusion.models.lidar.pillars import decorate_pillar_points, scatter_to_bev


def test_encoders_by_name_from_one_table():
    assert list(LIDAR_ENCODERS) == ["voxelnet", "voxelres", "pillars"]
    pcr, vs = (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), (0.5, 0.5, 4.0)
    enc = build_lidar_encoder(LidarEncoderConfig(type="pillars", out_channels=16, pfn_channels=8), pcr, vs)
    assert type(enc) is LIDAR_ENCODERS["pillars"][1]
    with pytest.raises(ValueError, match=r"lidar\.type: unknown encoder 'voxels' \(known: voxelnet, voxelres, pillars\)"):
        build_lidar_encoder(dataclasses.replace(LidarEncoderConfig(), type="voxels"), pcr, vs)
    with pytest.raises(TypeError, match="lidar.type 'pillars' takes a LidarEncoderConfig, got SimpleNamespace"):
        build_lidar_encoder(SimpleNamespace(type="pillars"), pcr, vs)


def test_pillar_decorations_hand_computed():
    pcr, vs = (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), (1.0, 1.0, 4.0)
    voxels = torch.zeros(1, 3, 5)
    voxels[0, 0] = torch.tensor([1.2, -0.6, 0.5, 0.3, 0.0])
    voxels[0, 1] = torch.tensor([1.8, -0.2, -0.5, 0.7, 0.1])
    coords = torch.tensor([[0, 0, 3, 5]])  # b, z, y, x: cell x in [1, 2), y in [-1, 0)
    out = decorate_pillar_points(voxels, torch.tensor([2]), coords, pcr, vs)
    assert out.shape == (1, 3, 11)
    torch.testing.assert_close(out[0, 0, 5:8], torch.tensor([-0.3, -0.2, 0.5]))  # minus mean (1.5, -0.4, 0)
    torch.testing.assert_close(out[0, 1, 8:11], torch.tensor([0.3, 0.3, -0.5]))  # minus centre (1.5, -0.5, 0)
    assert (out[0, 2] == 0).all()  # padding stays zero


def test_scatter_to_bev_places_features_at_their_cells():
    feats = torch.arange(6.0).view(3, 2)
    coords = torch.tensor([[0, 0, 1, 2], [1, 0, 0, 0], [1, 0, 2, 3]])
    bev = scatter_to_bev(feats, coords, batch_size=2, ny=3, nx=4)
    expected = torch.zeros(2, 2, 3, 4)
    expected[0, :, 1, 2] = feats[0]
    expected[1, :, 0, 0] = feats[1]
    expected[1, :, 2, 3] = feats[2]
    torch.testing.assert_close(bev, expected)


def test_pillars_encoder_shape_matches_grid():
    cfg = bevfusion_small()
    batch = make_batch(cfg, batch_size=2, num_boxes=3)
    enc = build_lidar_encoder(cfg.lidar, cfg.voxel.point_cloud_range, cfg.voxel.voxel_size)
    out = enc(batch.voxels, batch.voxel_coords, batch.voxel_num_points, 2)
    assert out.shape == (2, cfg.lidar.out_channels, 128, 128)
    out.sum().backward()
    assert enc.pfn.linear.weight.grad.abs().sum() > 0


def test_compressed_height_of_the_paper_grid():
    assert compressed_height(41, (1, 1, 0)) == 2  # 40 z-voxels of 0.2 m in [-5, 3], as TransFusion-L


def test_voxelnet_stride_8_and_height_compression():
    pytest.importorskip("spconv.pytorch")
    pcr, vs = (-6.0, -6.0, -5.0, 6.0, 6.0, 3.0), (0.075, 0.075, 0.2)
    cfg = LidarEncoderConfig(type="voxelnet", out_channels=256, output_stride=8)
    gen = torch.Generator().manual_seed(0)
    feats = []
    coords = []
    nums = []
    for b in range(2):
        pts = torch.rand(400, 5, generator=gen) * torch.tensor([12.0, 12.0, 4.0, 1.0, 0.0]) - torch.tensor([6.0, 6.0, 2.0, 0.0, 0.0])
        v, c, n = voxelize_reference(pts, pcr, vs, 10, 1000)
        feats.append(v)
        coords.append(torch.cat((torch.full((len(c), 1), b, dtype=torch.int32), c), 1))
        nums.append(n)
    enc = build_lidar_encoder(cfg, pcr, vs)
    out = enc(torch.cat(feats), torch.cat(coords), torch.cat(nums), 2)
    assert out.shape == (2, 256, 20, 20)  # 160 / 8 cells, 128 channels x height 2
    assert out.abs().sum() > 0
