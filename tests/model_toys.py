"""Fabricated ``Batch``es for model tests: random scenes with boxes, points inside them, six cameras.

Points are voxelised with a small torch reference here (first ``P`` points of a
voxel in input order), so the model tests do not depend on the Rust op.
"""

from __future__ import annotations

import math

import torch

from dgfusion.structures import Sample, collate

# nuScenes-like camera yaws (front, front right, front left, back, back left, back right).
CAMERA_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
ORIGINAL_IMAGE = (900, 1600)


def camera_matrices(image_size: tuple[int, int], height: float = 0.0):
    """``(camera_intrinsics, camera2lidar, lidar2image, img_aug_matrix)`` each ``(6, 4, 4)``.

    Pinhole cameras (f = 1266 px on 1600 x 900) looking horizontally along the yaws;
    the augmentation resizes to the target width and crops the bottom ``image_size[0]`` rows.
    """
    h, w = image_size
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = 1266.0
    k[0, 2], k[1, 2] = 800.0, 450.0
    scale = w / ORIGINAL_IMAGE[1]
    aug = torch.eye(4)
    aug[0, 0] = aug[1, 1] = scale
    aug[1, 3] = -(ORIGINAL_IMAGE[0] * scale - h)
    c2l = []
    for yaw in CAMERA_YAWS_DEG:
        a = math.radians(yaw)
        m = torch.eye(4)
        # columns: camera x (right), y (down), z (forward) in the LiDAR frame
        m[:3, 0] = torch.tensor([math.sin(a), -math.cos(a), 0.0])
        m[:3, 1] = torch.tensor([0.0, 0.0, -1.0])
        m[:3, 2] = torch.tensor([math.cos(a), math.sin(a), 0.0])
        m[2, 3] = height
        c2l.append(m)
    c2l = torch.stack(c2l)
    intr = k.expand(6, 4, 4).clone()
    l2i = intr @ torch.linalg.inv(c2l)
    return intr, c2l, l2i, aug.expand(6, 4, 4).clone()


def voxelize_reference(points: torch.Tensor, point_cloud_range, voxel_size, max_points: int, max_voxels: int):
    """``points (N, C)`` -> ``voxels (M, P, C)``, ``coords (M, 3)`` int32 ``(z, y, x)``, ``num_points (M,)``."""
    lo = torch.tensor(point_cloud_range[:3])
    size = torch.tensor(voxel_size)
    grid = torch.round((torch.tensor(point_cloud_range[3:]) - lo) / size).long()
    cell = torch.floor((points[:, :3] - lo) / size).long()
    inside = ((cell >= 0) & (cell < grid)).all(dim=1)
    points, cell = points[inside], cell[inside]
    key = (cell[:, 2] * grid[1] + cell[:, 1]) * grid[0] + cell[:, 0]
    uniq, inverse = torch.unique(key, return_inverse=True)
    # voxel order = first appearance, as spconv's point-to-voxel
    first = torch.full((len(uniq),), len(key), dtype=torch.long).scatter_reduce(0, inverse, torch.arange(len(key)), "amin")
    order = first.argsort()
    rank_of = torch.empty_like(order)
    rank_of[order] = torch.arange(len(order))
    vid = rank_of[inverse]
    keep = vid < max_voxels
    points, vid, cell = points[keep], vid[keep], cell[keep]
    m = min(len(uniq), max_voxels)
    sort = torch.sort(vid, stable=True)
    start = torch.searchsorted(sort.values, torch.arange(m))
    slot = torch.empty_like(vid)
    slot[sort.indices] = torch.arange(len(vid)) - start[sort.values]
    ok = slot < max_points
    voxels = torch.zeros(m, max_points, points.shape[1])
    voxels[vid[ok], slot[ok]] = points[ok]
    num = torch.bincount(vid[ok], minlength=m).int()
    coords = torch.zeros(m, 3, dtype=torch.int32)
    coords[vid] = cell[:, [2, 1, 0]].int()
    return voxels, coords, num


def random_boxes(n: int, gen: torch.Generator, extent: float = 40.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` boxes ``(n, 9)`` with car-like to cone-like sizes inside ``[-extent, extent]^2``, labels ``(n,)``."""
    labels = torch.randint(0, 10, (n,), generator=gen)
    boxes = torch.zeros(n, 9)
    boxes[:, :2] = (torch.rand(n, 2, generator=gen) * 2 - 1) * extent
    boxes[:, 2] = -1.0 + torch.rand(n, generator=gen)
    boxes[:, 3:6] = torch.tensor([0.5, 0.5, 1.0]) + torch.rand(n, 3, generator=gen) * torch.tensor([4.0, 1.5, 1.0])
    boxes[:, 6] = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    boxes[:, 7:9] = torch.randn(n, 2, generator=gen)
    return boxes, labels


def points_in_boxes(boxes: torch.Tensor, per_box: int, gen: torch.Generator) -> torch.Tensor:
    """Uniform points ``(n * per_box, 5)`` inside each box (intensity random, time lag 0)."""
    n = boxes.shape[0]
    local = (torch.rand(n, per_box, 3, generator=gen) - 0.5) * boxes[:, None, 3:6]
    c, s = boxes[:, 6].cos()[:, None], boxes[:, 6].sin()[:, None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[:, None, 1]
    z = local[..., 2] + boxes[:, None, 2]
    pts = torch.stack((x, y, z, torch.rand(n, per_box, generator=gen), torch.zeros(n, per_box)), dim=-1)
    return pts.reshape(-1, 5)


def make_sample(cfg, num_boxes: int = 4, seed: int = 0, background: int = 2000, per_box: int = 60) -> Sample:
    """A random :class:`Sample` sized by the ``DetectorConfig`` (range, voxels, image size)."""
    gen = torch.Generator().manual_seed(seed)
    pcr = cfg.voxel.point_cloud_range
    extent = 0.7 * min(pcr[3], pcr[4])
    boxes, labels = random_boxes(num_boxes, gen, extent)
    bg = torch.rand(background, 5, generator=gen)
    bg[:, 0] = (bg[:, 0] * 2 - 1) * pcr[3]
    bg[:, 1] = (bg[:, 1] * 2 - 1) * pcr[4]
    bg[:, 2] = -1.8 + 0.1 * bg[:, 2]
    points = torch.cat((bg, points_in_boxes(boxes, per_box, gen)))
    voxels, coords, num = voxelize_reference(
        points, pcr, cfg.voxel.voxel_size, cfg.voxel.max_points_per_voxel, cfg.voxel.max_voxels_train
    )
    h, w = cfg.data.image_size
    intr, c2l, l2i, aug = camera_matrices((h, w))
    return Sample(
        points=points,
        voxels=voxels,
        voxel_coords=coords,
        voxel_num_points=num,
        images=torch.randn(6, 3, h, w, generator=gen),
        camera_intrinsics=intr,
        camera2lidar=c2l,
        lidar2image=l2i,
        img_aug_matrix=aug,
        lidar_aug_matrix=torch.eye(4),
        gt_boxes=boxes,
        gt_labels=labels,
        meta={"token": f"toy{seed}"},
    )


def make_batch(cfg, batch_size: int = 1, num_boxes: int = 4, seed: int = 0, **kwargs):
    return collate([make_sample(cfg, num_boxes, seed + i, **kwargs) for i in range(batch_size)])
