"""The typed records that flow between pipeline stages.

A :class:`Sample` is what ``Dataset[i]`` returns; :func:`collate` stacks samples
into a :class:`Batch`; a detector's ``forward(batch)`` returns a loss dict in
training mode and a list of :class:`Detections` (one per sample) in eval mode.
All boxes are in the LiDAR frame of the sample's keyframe (see
:mod:`dgfusion.conventions`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch


@dataclass
class Sample:
    """One keyframe, ready for a model.

    Shapes: ``points (N, 5)`` x, y, z, intensity, time lag [s];
    ``voxels (M, P, 5)``, ``voxel_coords (M, 3)`` int32 ``(z, y, x)``,
    ``voxel_num_points (M,)`` int32; ``images (6, 3, H, W)`` float32, normalised;
    ``camera_intrinsics``, ``camera2lidar``, ``lidar2image``, ``img_aug_matrix``
    ``(6, 4, 4)``; ``lidar_aug_matrix (4, 4)`` (the augmentation applied to the
    points, identity at evaluation); ``gt_boxes (K, 9)``, ``gt_labels (K,)`` int64.
    ``meta`` holds the sample token, per-box metadata and anything else the
    evaluation edge needs (ego pose, LiDAR calibration).
    """

    points: torch.Tensor
    voxels: torch.Tensor
    voxel_coords: torch.Tensor
    voxel_num_points: torch.Tensor
    images: torch.Tensor
    camera_intrinsics: torch.Tensor
    camera2lidar: torch.Tensor
    lidar2image: torch.Tensor
    img_aug_matrix: torch.Tensor
    lidar_aug_matrix: torch.Tensor
    gt_boxes: torch.Tensor
    gt_labels: torch.Tensor
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class Batch:
    """``B`` samples stacked for a forward pass.

    ``voxel_coords (M, 4)`` int32 is ``(batch_index, z, y, x)`` as in OpenPCDet;
    per-sample variable-size tensors (points, boxes, labels) stay lists.
    """

    points: list[torch.Tensor]
    voxels: torch.Tensor
    voxel_coords: torch.Tensor
    voxel_num_points: torch.Tensor
    images: torch.Tensor
    camera_intrinsics: torch.Tensor
    camera2lidar: torch.Tensor
    lidar2image: torch.Tensor
    img_aug_matrix: torch.Tensor
    lidar_aug_matrix: torch.Tensor
    gt_boxes: list[torch.Tensor]
    gt_labels: list[torch.Tensor]
    metas: list[dict[str, Any]]

    @property
    def batch_size(self) -> int:
        return len(self.metas)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        """Moves every tensor (and tensor list) to ``device``; metas stay on the host."""

        def move(value):
            if isinstance(value, torch.Tensor):
                return value.to(device, non_blocking=non_blocking)
            if isinstance(value, list) and value and isinstance(value[0], torch.Tensor):
                return [v.to(device, non_blocking=non_blocking) for v in value]
            return value

        return replace(self, **{f.name: move(getattr(self, f.name)) for f in fields(self)})


def collate(samples: list[Sample]) -> Batch:
    """Stacks samples; voxel coordinates get their batch index prepended."""
    if not samples:
        raise ValueError("collate: samples is empty")
    coords = [
        torch.cat((torch.full((s.voxel_coords.shape[0], 1), i, dtype=torch.int32), s.voxel_coords.to(torch.int32)), dim=1)
        for i, s in enumerate(samples)
    ]
    return Batch(
        points=[s.points for s in samples],
        voxels=torch.cat([s.voxels for s in samples]),
        voxel_coords=torch.cat(coords),
        voxel_num_points=torch.cat([s.voxel_num_points for s in samples]),
        images=torch.stack([s.images for s in samples]),
        camera_intrinsics=torch.stack([s.camera_intrinsics for s in samples]),
        camera2lidar=torch.stack([s.camera2lidar for s in samples]),
        lidar2image=torch.stack([s.lidar2image for s in samples]),
        img_aug_matrix=torch.stack([s.img_aug_matrix for s in samples]),
        lidar_aug_matrix=torch.stack([s.lidar_aug_matrix for s in samples]),
        gt_boxes=[s.gt_boxes for s in samples],
        gt_labels=[s.gt_labels for s in samples],
        metas=[s.meta for s in samples],
    )


@dataclass
class Detections:
    """Detections of one sample: ``boxes (K, 9)`` LiDAR frame, ``scores (K,)``, ``labels (K,)`` int64."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls, device: torch.device | str = "cpu") -> "Detections":
        return cls(
            torch.zeros((0, 9), device=device),
            torch.zeros((0,), device=device),
            torch.zeros((0,), dtype=torch.int64, device=device),
        )
