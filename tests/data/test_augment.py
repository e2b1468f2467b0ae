"""Augmentations: points, boxes and camera matrices stay consistent."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from dgfusion.data.augment import (
    apply_image_augmentation,
    box_corners,
    image_aug_matrix,
    lidar_augmentation,
    project_points,
    sample_image_augmentation,
    sample_lidar_augmentation,
    transform_boxes,
    transform_points,
)
from dgfusion.data.config import AugmentConfig


def _random_boxes(rng, n=6):
    boxes = np.zeros((n, 9))
    boxes[:, :2] = rng.uniform(-20, 20, (n, 2))
    boxes[:, 2] = rng.uniform(-1, 1, n)
    boxes[:, 3:6] = rng.uniform(0.5, 5, (n, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, n)
    boxes[:, 7:9] = rng.normal(0, 3, (n, 2))
    return boxes.astype(np.float32)


def _same_corner_sets(a, b, atol):
    """Each box's 8 corners in ``a`` equal those in ``b`` up to order (flips reorder them)."""
    for ca, cb in zip(a, b):
        d = np.linalg.norm(ca[:, None] - cb[None], axis=-1)
        assert d.min(axis=1).max() < atol and d.min(axis=0).max() < atol


def test_hand_computed_cases():
    box = np.array([[1.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0]], dtype=np.float32)
    rotated = transform_boxes(box, lidar_augmentation(angle=math.pi / 2))
    np.testing.assert_allclose(rotated[0], [0, 1, 0, 4, 2, 1.5, math.pi / 2, 0, 1], atol=1e-6)
    yawed = box.copy()
    yawed[0, 6] = 0.3
    flipped_x = transform_boxes(yawed, lidar_augmentation(flip_x=True))
    np.testing.assert_allclose(flipped_x[0], [-1, 0, 0, 4, 2, 1.5, math.pi - 0.3, -1, 0], atol=1e-6)
    flipped_y = transform_boxes(yawed, lidar_augmentation(flip_y=True))
    np.testing.assert_allclose(flipped_y[0], [1, 0, 0, 4, 2, 1.5, -0.3, 1, 0], atol=1e-6)
    scaled = transform_boxes(box, lidar_augmentation(scale=1.1, translation=(0.5, -1.0, 0.2)))
    np.testing.assert_allclose(scaled[0], [1.6, -1.0, 0.2, 4.4, 2.2, 1.65, 0, 1.1, 0], atol=1e-6)


@pytest.mark.parametrize("seed", range(8))
def test_box_corners_follow_the_point_transform(seed):
    """Corners of the transformed boxes = transformed corners; points inside stay inside."""
    rng = np.random.default_rng(seed)
    boxes = _random_boxes(rng)
    m = sample_lidar_augmentation(rng, AugmentConfig())
    moved = transform_boxes(boxes, m)
    corners = box_corners(boxes)
    moved_corners = transform_points(corners.reshape(-1, 3), m).reshape(-1, 8, 3)
    _same_corner_sets(box_corners(moved), moved_corners, atol=1e-3)
    assert np.all(moved[:, 6] >= -math.pi) and np.all(moved[:, 6] < math.pi)


def test_sampled_ranges_follow_the_config():
    cfg = AugmentConfig()
    rng = np.random.default_rng(0)
    mats = np.stack([sample_lidar_augmentation(rng, cfg) for _ in range(400)])
    scales = np.cbrt(np.abs(np.linalg.det(mats[:, :3, :3])))
    assert scales.min() >= 0.9 and scales.max() <= 1.1
    np.testing.assert_allclose(mats[:, :3, 3].std(axis=0), 0.5, rtol=0.15)
    flips = np.linalg.det(mats[:, :3, :3]) < 0
    assert 0.3 < flips.mean() < 0.7  # two independent p = 0.5 flips: odd count with p = 0.5


def _dot_image(w, h, u, v):
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[v - 2 : v + 3, u - 2 : u + 3] = 255
    return Image.fromarray(img)


@pytest.mark.parametrize("seed", range(6))
def test_image_aug_matrix_matches_pil(seed):
    """A bright dot lands where ``img_aug_matrix`` says, for random resize/crop/flip/rotation."""
    rng = np.random.default_rng(seed)
    w, h, u, v = 400, 225, int(rng.integers(150, 250)), int(rng.integers(130, 200))
    params = sample_image_augmentation((w, h), (64, 176), AugmentConfig(), rng)
    out = np.asarray(apply_image_augmentation(_dot_image(w, h, u, v), params), dtype=np.float64)[..., 0]
    assert out.shape == (64, 176)
    ys, xs = np.nonzero(out)
    centroid = np.array([(xs * out[ys, xs]).sum(), (ys * out[ys, xs]).sum()]) / out[ys, xs].sum() + 0.5
    m = image_aug_matrix(params)
    np.testing.assert_allclose(m[:2, :2] @ [u + 0.5, v + 0.5] + m[:2, 3], centroid, atol=0.15)


def test_eval_image_augmentation_is_deterministic_and_bevfusion_like():
    cfg = AugmentConfig()
    params = sample_image_augmentation((1600, 900), (256, 704), cfg, None)
    # BEVFusion at evaluation: resize by mean(0.38, 0.55) = 0.465 -> 744 x 418, centred / bottom crop.
    assert params["resize_wh"] == (744, 418) and params["crop_xy"] == (20, 162)
    assert not params["flip"] and params["rotate"] == 0.0
    assert sample_image_augmentation((1600, 900), (256, 704), cfg, None) == params


@pytest.mark.parametrize("seed", range(6))
def test_projected_box_corners_land_on_the_same_pixels(seed):
    """Original corners projected with the original matrices == augmented corners through
    the augmented pipeline, mapped back by the image augmentation."""
    rng = np.random.default_rng(seed)
    cfg = AugmentConfig()
    intrinsics = np.array([[300.0, 0, 200], [0, 300.0, 112], [0, 0, 1]])
    camera2lidar = np.eye(4)
    camera2lidar[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera looks along +x
    camera2lidar[:3, 3] = [1.0, 0.0, 1.5]
    lidar2image = np.eye(4)
    lidar2image[:3, :3] = intrinsics
    lidar2image = lidar2image @ np.linalg.inv(camera2lidar)
    boxes = _random_boxes(rng)
    boxes[:, 0] = rng.uniform(8, 30, len(boxes))
    corners = box_corners(boxes).reshape(-1, 3)
    before = project_points(corners, lidar2image, np.eye(4), np.eye(4))

    lidar_aug = sample_lidar_augmentation(rng, cfg)
    img_aug = image_aug_matrix(sample_image_augmentation((400, 225), (64, 176), cfg, rng))
    moved = transform_boxes(boxes, lidar_aug)
    after = project_points(box_corners(moved).reshape(-1, 3), lidar2image, img_aug, lidar_aug)
    expected = before @ img_aug[:3, :3].T + img_aug[:3, 3]
    # Flips reorder corners within a box: compare per box as sets of pixels.
    _same_corner_sets(after.reshape(-1, 8, 3), expected.reshape(-1, 8, 3), atol=1e-2)
