"""DIPM, the Difficulty-aware Instance Pair Matcher: a thin wrapper of the Rust matcher."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgfusion import ops
from dgfusion.models.dgfusion.ifg import Instances


@dataclass
class SampleMatches:
    """The instance pairs of one sample, on the CPU (small; for PGIE/IGPE, logging and drawing).

    ``eip (N_E, 2)`` rows ``[lidar, camera]``; ``c_hip`` rows ``[camera, lidar]``;
    ``l_hip`` rows ``[lidar, camera]`` (int64). ``eip_iou (N_E,)`` and the stage-2
    dot-product similarities ``c_hip_similarity``, ``l_hip_similarity``.
    ``lidar_centres (N_L, 2)``, ``camera_centres (N_C, 2)`` metric ``(x, y)`` and the
    proposals' ``*_labels``, ``*_scores`` so the pairs can be drawn.
    """

    eip: torch.Tensor
    c_hip: torch.Tensor
    l_hip: torch.Tensor
    eip_iou: torch.Tensor
    c_hip_similarity: torch.Tensor
    l_hip_similarity: torch.Tensor
    lidar_centres: torch.Tensor
    camera_centres: torch.Tensor
    lidar_labels: torch.Tensor
    camera_labels: torch.Tensor
    lidar_scores: torch.Tensor
    camera_scores: torch.Tensor


class DifficultyAwarePairMatcher:
    """Per sample: stage 1 (LiDAR-dominant BEV-IoU >= eta, EIP), stage 2 (same-modality
    dot products, C-HIP and L-HIP), then the category-group filter; see
    :func:`dgfusion.ops.match_instances`.

    Boxes, labels and features are detached and copied to the CPU (they are
    small); the stage-2 dot products compare LiDAR with LiDAR and camera with
    camera features, so ``I_L`` and ``I_C`` may have different widths.
    """

    def __init__(self, eta: float, grouping: str | tuple[int, ...]) -> None:
        self.eta = float(eta)
        self.grouping = grouping if isinstance(grouping, str) else [int(g) for g in grouping]

    def __call__(self, lidar: Instances, camera: Instances) -> SampleMatches:
        def cpu(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
            return t.detach().to("cpu", dtype)

        result = ops.match_instances(
            cpu(lidar.boxes, torch.float32),
            cpu(camera.boxes, torch.float32),
            cpu(lidar.features, torch.float32),
            cpu(camera.features, torch.float32),
            cpu(lidar.labels, torch.int64),
            cpu(camera.labels, torch.int64),
            iou_threshold=self.eta,
            grouping=self.grouping,
        )
        return SampleMatches(
            eip=result.eip.long(),
            c_hip=result.c_hip.long(),
            l_hip=result.l_hip.long(),
            eip_iou=result.eip_iou,
            c_hip_similarity=result.c_hip_similarity,
            l_hip_similarity=result.l_hip_similarity,
            lidar_centres=cpu(lidar.centres, torch.float32),
            camera_centres=cpu(camera.centres, torch.float32),
            lidar_labels=cpu(lidar.labels, torch.int64),
            camera_labels=cpu(camera.labels, torch.int64),
            lidar_scores=cpu(lidar.scores, torch.float32),
            camera_scores=cpu(camera.scores, torch.float32),
        )
