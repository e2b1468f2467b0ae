"""Camera branch: BEV pooling, LSS frustum geometry, LiDAR depth hints, encoder shapes."""

from __future__ import annotations

import math

import torch
from model_toys import camera_matrices, make_batch

from dgfusion.config import bevfusion_small
from dgfusion.models.camera import CameraEncoder
from dgfusion.models.camera.bev_pool import bev_pool
from dgfusion.models.camera.lss import create_frustum, frustum_to_lidar, lidar_depth_maps

XB, YB, ZB = (-2.0, 2.0, 1.0), (-1.5, 1.5, 0.5), (-1.0, 1.0, 1.0)


def naive_bev_pool(geom, feats, xbound, ybound, zbound):
    """Point-by-point loop: the reference for ``bev_pool``."""
    nx = round((xbound[1] - xbound[0]) / xbound[2])
    ny = round((ybound[1] - ybound[0]) / ybound[2])
    nz = round((zbound[1] - zbound[0]) / zbound[2])
    b, c = geom.shape[0], feats.shape[-1]
    out = torch.zeros(b, nz * c, ny, nx, dtype=feats.dtype)
    g, f = geom.reshape(b, -1, 3), feats.reshape(b, -1, c)
    for i in range(b):
        for p in range(g.shape[1]):
            x, y, z = g[i, p].tolist()
            ix = math.floor((x - xbound[0]) / xbound[2])
            iy = math.floor((y - ybound[0]) / ybound[2])
            iz = math.floor((z - zbound[0]) / zbound[2])
            if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz:
                out[i, iz * c : (iz + 1) * c, iy, ix] += f[i, p]
    return out


def random_geom(shape, gen):
    lo = torch.tensor([XB[0], YB[0], ZB[0]]) - 0.5
    hi = torch.tensor([XB[1], YB[1], ZB[1]]) + 0.5  # some points fall outside
    return lo + (hi - lo) * torch.rand(*shape, 3, generator=gen, dtype=torch.float64)


def test_bev_pool_matches_naive_loop():
    gen = torch.Generator().manual_seed(0)
    geom = random_geom((2, 3, 4, 2, 5), gen)
    feats = torch.randn(2, 3, 4, 2, 5, 6, generator=gen, dtype=torch.float64)
    out = bev_pool(geom, feats, XB, YB, ZB)
    assert out.shape == (2, 2 * 6, 6, 4)
    torch.testing.assert_close(out, naive_bev_pool(geom, feats, XB, YB, ZB))


def test_bev_pool_gradcheck():
    gen = torch.Generator().manual_seed(1)
    geom = random_geom((1, 2, 2, 3), gen)
    feats = torch.randn(1, 2, 2, 3, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: bev_pool(geom, f, XB, YB, ZB), (feats,))


def test_frustum_point_maps_to_expected_lidar_point():
    # Camera at (0.5, 0, 1.6) looking along +x: camera x (right) = -y, y (down) = -z, z (forward) = +x.
    c2l = torch.eye(4)
    c2l[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2l[:3, 3] = torch.tensor([0.5, 0.0, 1.6])
    k = torch.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = 100.0, 120.0, 50.0, 40.0
    aug = torch.eye(4)  # resize by 0.5, crop 5 px left and 10 px top
    aug[0, 0] = aug[1, 1] = 0.5
    aug[0, 3], aug[1, 3] = -5.0, -10.0
    lidar_aug = torch.eye(4)  # rotate 90 degrees about z, translate (1, 2, 0)
    lidar_aug[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    lidar_aug[:3, 3] = torch.tensor([1.0, 2.0, 0.0])
    u_aug, v_aug, d = 30.0, 12.0, 7.0
    frustum = torch.tensor([u_aug, v_aug, d]).view(1, 1, 1, 3)
    got = frustum_to_lidar(frustum, c2l[None, None], k[None, None], aug[None, None], lidar_aug[None])
    u, v = (u_aug + 5.0) / 0.5, (v_aug + 10.0) / 0.5  # original pixel (70, 44)
    xc, yc = (u - 50.0) * d / 100.0, (v - 40.0) * d / 120.0  # camera frame (1.4, 0.2333, 7)
    lidar = torch.tensor([0.5 + d, -xc, 1.6 - yc])
    expected = torch.tensor([-lidar[1] + 1.0, lidar[0] + 2.0, lidar[2]])
    torch.testing.assert_close(got.view(3), expected)


def test_frustum_spans_image_and_depth_bins():
    fr = create_frustum((64, 176), (8, 22), (1.0, 60.0, 0.5))
    assert fr.shape == (118, 8, 22, 3)
    assert fr[..., 0].min() == 0 and fr[..., 0].max() == 175
    assert fr[..., 1].max() == 63
    torch.testing.assert_close(fr[:, 0, 0, 2], torch.arange(1.0, 60.0, 0.5))


def test_depth_hints_round_trip_frustum_geometry():
    """A frustum point lifted to the LiDAR frame projects back to its pixel at its depth."""
    size = (64, 176)
    intr, c2l, l2i, aug = camera_matrices(size, height=1.6)
    lidar_aug = torch.eye(4)
    lidar_aug[:3, :3] = torch.tensor([[0.8, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]])
    lidar_aug[:3, 3] = torch.tensor([0.3, -0.2, 0.1])
    cams, pixels, depths = [0, 3, 5], [(40.5, 20.5), (100.5, 50.5), (140.5, 3.5)], [5.0, 12.5, 33.0]
    points = []
    for cam, (u, v), d in zip(cams, pixels, depths):
        fr = torch.tensor([u, v, d]).view(1, 1, 1, 3)
        p = frustum_to_lidar(fr, c2l[None, cam : cam + 1], intr[None, cam : cam + 1], aug[None, cam : cam + 1], lidar_aug[None])
        points.append(p.view(1, 3))
    pts = torch.cat((torch.cat(points), torch.zeros(3, 2)), dim=1)
    depth = lidar_depth_maps([pts], l2i[None], aug[None], lidar_aug[None], size)
    assert depth.shape == (1, 6, 1, 64, 176)
    for cam, (u, v), d in zip(cams, pixels, depths):
        assert math.isclose(float(depth[0, cam, 0, int(v), int(u)]), d, rel_tol=1e-4)
    assert int((depth > 0).sum()) == 3  # away from the overlaps, each point lands in one camera


def test_camera_encoder_shapes_on_the_lidar_grid():
    cfg = bevfusion_small()
    torch.manual_seed(0)
    batch = make_batch(cfg, batch_size=1, num_boxes=2)
    for hints in (False, True):
        cfg.camera.use_depth_hints = hints
        enc = CameraEncoder(cfg.camera, cfg.data.image_size)
        with torch.no_grad():
            out = enc(batch)
        assert out.shape == (1, cfg.camera.out_channels, 128, 128)
        assert torch.isfinite(out).all() and out.abs().sum() > 0


def test_backbone_loads_weights_from_a_local_file(tmp_path):
    import pytest
    import timm

    from dgfusion.models.camera.backbone import ImageBackbone

    kwargs = {"channels": [16, 32, 64, 128], "stem_width": 16}
    torch.manual_seed(1)
    source = timm.create_model("resnet10t", pretrained=False, channels=(16, 32, 64, 128), stem_width=16)
    path = tmp_path / "resnet10t.pth"
    torch.save(source.state_dict(), path)
    loaded = ImageBackbone("resnet10t", (2, 3, 4), (64, 176), str(path), kwargs).net.state_dict()
    reference = source.state_dict()
    shared = [k for k in loaded if k in reference]
    assert len(shared) == len(loaded) and any("layer4" in k for k in shared)
    for key in shared:
        torch.testing.assert_close(loaded[key], reference[key])
    with pytest.raises(FileNotFoundError, match="camera.pretrained_path"):
        ImageBackbone("resnet10t", (2, 3, 4), (64, 176), str(tmp_path / "missing.pth"), kwargs)
    with pytest.raises(ValueError, match="camera.pretrained_path"):
        ImageBackbone("resnet18", (2, 3, 4), (64, 176), str(path))
