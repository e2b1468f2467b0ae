"""``points_to_depth_maps`` against a plain numpy projection (OpenPCDet's DepthLSS formula)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dgfusion.ops import points_to_depth_maps


def camera(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random pinhole camera (LiDAR -> pixels, 4 x 4) looking roughly along a random horizontal direction."""
    yaw = rng.uniform(-np.pi, np.pi)
    # camera axes (x right, y down, z forward) in the LiDAR frame
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = np.stack((right, down, fwd))
    lidar2cam[:3, 3] = rng.normal(0, 0.5, 3)
    k = np.eye(4)
    k[0, 0] = k[1, 1] = rng.uniform(0.5, 1.0) * w
    k[0, 2], k[1, 2] = w / 2 + rng.uniform(-3, 3), h / 2 + rng.uniform(-3, 3)
    return k @ lidar2cam


def reference(points: np.ndarray, lidar2image: np.ndarray, h: int, w: int) -> np.ndarray:
    """OpenPCDet's per-camera projection and write, in float64, one point at a time."""
    out = np.zeros((len(lidar2image), h, w))
    for n, m in enumerate(lidar2image.astype(np.float64)):
        for p in points[:, :3].astype(np.float64):
            a, b, d, _ = m @ np.append(p, 1.0)
            if d <= 1e-5:
                continue
            u, v = a / d, b / d
            if 0 <= u < w and 0 <= v < h:
                out[n, int(v), int(u)] = d
    return out


def points_in_distinct_pixels(rng, lidar2image, h, w, n):
    """Back-projects ``n`` distinct pixel centres of camera 0 at random depths."""
    cells = rng.choice(h * w, size=n, replace=False)
    uv = np.stack((cells % w + rng.uniform(0.05, 0.95, n), cells // w + rng.uniform(0.05, 0.95, n)), 1)
    d = rng.uniform(1.0, 60.0, n)
    cam = np.concatenate((uv * d[:, None], d[:, None], np.ones((n, 1))), 1)
    return (np.linalg.inv(lidar2image[0].astype(np.float64)) @ cam.T).T[:, :3]


def test_matches_reference_where_a_pixel_holds_one_point():
    rng = np.random.default_rng(0)
    h, w = 24, 40
    mats = np.stack([camera(rng, h, w) for _ in range(3)]).astype(np.float32)
    pts = points_in_distinct_pixels(rng, mats, h, w, 300).astype(np.float32)
    noise = rng.uniform(-30, 30, (200, 3)).astype(np.float32)  # elsewhere, mostly off camera 0
    pts = np.concatenate((pts, np.concatenate((noise, rng.uniform(0, 1, (200, 2)).astype(np.float32)), 1)[:, :3]))
    out = points_to_depth_maps(pts, mats, (h, w))
    assert out.shape == (3, h, w) and out.dtype == np.float32
    # camera 0 holds one point per pixel except where a noise point shares it: compare those pixels
    ref = reference(pts, mats, h, w)
    counts = np.zeros((3, h, w), int)
    for n in range(3):
        for p in pts.astype(np.float64):
            a, b, d, _ = mats[n].astype(np.float64) @ np.append(p, 1.0)
            if d > 1e-5 and 0 <= a / d < w and 0 <= b / d < h:
                counts[n, int(b / d), int(a / d)] += 1
    single = counts == 1
    assert single[0].sum() > 250
    np.testing.assert_allclose(out[single], ref[single], rtol=1e-6)
    assert (out[counts == 0] == 0).all()


def test_nearest_point_wins_and_order_does_not_matter():
    rng = np.random.default_rng(1)
    h, w = 16, 16
    mats = camera(rng, h, w)[None].astype(np.float32)
    base = points_in_distinct_pixels(rng, mats, h, w, 20)
    # the same rays at 1.5x and 3x the depth: same pixel, farther
    cam_origin = np.linalg.inv(mats[0].astype(np.float64))[:3, 3]
    rays = base - cam_origin
    pts = np.concatenate((cam_origin + 3 * rays, base, cam_origin + 1.5 * rays)).astype(np.float32)
    out = points_to_depth_maps(pts, mats, (h, w))
    expected = points_to_depth_maps(base.astype(np.float32), mats, (h, w))
    np.testing.assert_array_equal(out, expected)
    shuffled = points_to_depth_maps(pts[rng.permutation(len(pts))], mats, (h, w))
    np.testing.assert_array_equal(out, shuffled)


def test_torch_in_torch_out_and_extra_columns():
    rng = np.random.default_rng(2)
    mats = camera(rng, 8, 8)[None].astype(np.float32)
    pts = points_in_distinct_pixels(rng, mats, 8, 8, 10).astype(np.float32)
    padded = np.concatenate((pts, np.ones((10, 2), np.float32)), 1)
    out = points_to_depth_maps(torch.from_numpy(padded), torch.from_numpy(mats), [8, 8])
    assert isinstance(out, torch.Tensor) and out.shape == (1, 8, 8)
    np.testing.assert_array_equal(out.numpy(), points_to_depth_maps(pts, mats, (8, 8)))


@pytest.mark.parametrize(
    "points, mats, size, exc, name",
    [
        (np.zeros((4, 2)), np.eye(4)[None], (8, 8), ValueError, "points"),
        (np.zeros(4), np.eye(4)[None], (8, 8), ValueError, "points"),
        (np.zeros((4, 3)), np.eye(4), (8, 8), ValueError, "lidar2image"),
        (np.zeros((4, 3)), np.ones((2, 3, 4)), (8, 8), ValueError, "lidar2image"),
        (np.zeros((4, 3)), np.full((1, 4, 4), np.nan), (8, 8), ValueError, "lidar2image"),
        (np.zeros((4, 3)), np.eye(4)[None], (0, 8), ValueError, "image_size"),
        (np.zeros((4, 3)), np.eye(4)[None], (8,), ValueError, "image_size"),
        (np.zeros((4, 3)), np.eye(4)[None], (8.5, 8), TypeError, "image_size"),
        (np.array([["a", "b", "c"]]), np.eye(4)[None], (8, 8), TypeError, "points"),
    ],
)
def test_bad_input_names_the_argument(points, mats, size, exc, name):
    with pytest.raises(exc, match=name):
        points_to_depth_maps(points, mats, size)


def test_huge_image_is_refused_not_allocated():
    with pytest.raises(ValueError, match="image_size"):
        points_to_depth_maps(np.zeros((1, 3)), np.eye(4)[None], (2**40, 2**40))
