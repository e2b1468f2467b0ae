"""IFG, the Instance-level Feature Generator: proposals, key samples, instance features."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dgfusion import ops
from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.config import DGFusionConfig
from dgfusion.models.dgfusion.gcnet import GlobalContext
from dgfusion.models.heads.centerpoint import CenterPointHead, Proposals, decode_proposals

# Number of key samples per strategy (Table "sampling strategy"; concatenation order
# centre, vertices, boundary mid-points).
NUM_KEY_SAMPLES = {"center": 1, "center_vertices": 5, "center_midpoints": 5, "center_vertices_midpoints": 9}


@dataclass
class Instances:
    """Instances of one sample (one modality).

    ``features (N, S * C)``: the ``S`` key-sample features concatenated, the
    centre sample first (``features[:, :C]``); ``boxes (N, 9)`` (detached),
    ``scores (N,)``, ``labels (N,)`` int64 of the proposals they come from.
    """

    features: torch.Tensor
    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def centres(self) -> torch.Tensor:
        """``(N, 2)`` metric BEV centres ``(x, y)``."""
        return self.boxes[:, :2]


@dataclass
class IFGOutput:
    """``camera_context``: ``F_C' (B, C_C, H, W)``; the raw head outputs (for the
    proposal losses; in eval mode only the heatmaps and the shared maps, see
    :class:`CenterPointHead`); the instances of each sample."""

    camera_context: torch.Tensor
    lidar_preds: list[dict[str, torch.Tensor]]
    camera_preds: list[dict[str, torch.Tensor]]
    lidar: list[Instances]
    camera: list[Instances]


def key_sample_points(boxes: torch.Tensor | np.ndarray, strategy: str) -> torch.Tensor | np.ndarray:
    """Metric BEV key samples ``(N, S, 2)`` of ``boxes (N, >=7)`` (a tensor, or an array for an array).

    With heading ``u = (cos yaw, sin yaw)`` and left normal ``v = (-sin yaw, cos yaw)``,
    the rotated rectangle has vertices ``c +- dx/2 u +- dy/2 v`` (order front-left,
    front-right, back-right, back-left) and boundary mid-points ``c + dx/2 u``
    (front), ``c - dx/2 u`` (back), ``c + dy/2 v`` (left), ``c - dy/2 v`` (right).
    """
    if strategy not in NUM_KEY_SAMPLES:
        raise ValueError(f"key_samples: expected one of {sorted(NUM_KEY_SAMPLES)}, got {strategy!r}")
    xp = np if isinstance(boxes, np.ndarray) else torch
    centre = boxes[:, 0:2]
    cos, sin = xp.cos(boxes[:, 6]), xp.sin(boxes[:, 6])
    half_u = xp.stack((cos, sin), -1) * (boxes[:, 3:4] / 2)
    half_v = xp.stack((-sin, cos), -1) * (boxes[:, 4:5] / 2)
    points = [centre]
    if "vertices" in strategy:
        points += [centre + half_u + half_v, centre + half_u - half_v, centre - half_u - half_v, centre - half_u + half_v]
    if "midpoints" in strategy:
        points += [centre + half_u, centre - half_u, centre + half_v, centre - half_v]
    return xp.stack(points, 1)


def _sampled_in_rust(bev: torch.Tensor) -> bool:
    """True where no gradient is needed from a float32 CPU map (eval): there
    :func:`dgfusion.ops.bilinear_sample` gives grid_sample's values at a fraction of its
    set-up, and the key points are computed in numpy (microseconds an op, not tens)."""
    return bev.device.type == "cpu" and bev.dtype == torch.float32 and not (torch.is_grad_enabled() and bev.requires_grad)


def sample_bev(bev: torch.Tensor, xy: torch.Tensor | np.ndarray, grid: BevGrid) -> torch.Tensor:
    """Bilinear samples of one map ``bev (C, H, W)`` at metric points ``xy (M, 2)`` -> ``(M, C)``.

    ``grid_sample`` with ``align_corners=False`` on :meth:`BevGrid.to_grid_sample`
    coordinates: a cell centre returns that cell's value; outside the map the map
    is zero-padded. Half-precision maps are sampled in float32 (as autocast does), so
    the coordinates never lose precision; float64 stays float64.
    """
    if _sampled_in_rust(bev):
        points = xy.detach().cpu().double().numpy() if isinstance(xy, torch.Tensor) else np.asarray(xy, np.float64)
        rc = grid.to_cell(points)
        return ops.bilinear_sample(bev, rc[:, 0], rc[:, 1])
    dtype = torch.float64 if bev.dtype == torch.float64 else torch.float32
    g = grid.to_grid_sample(xy.to(dtype)).view(1, 1, -1, 2)
    out = F.grid_sample(bev.unsqueeze(0).to(dtype), g, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.view(bev.shape[0], -1).t()


def instance_features(bev: torch.Tensor, boxes: torch.Tensor, strategy: str, grid: BevGrid) -> torch.Tensor:
    """Concatenated key-sample features ``(N, S * C)`` of ``boxes (N, 9)`` on ``bev (C, H, W)``."""
    if _sampled_in_rust(bev):
        boxes = boxes.detach().cpu().double().numpy()
    points = key_sample_points(boxes, strategy)  # (N, S, 2)
    n, s, _ = points.shape
    return sample_bev(bev, points.reshape(n * s, 2), grid).reshape(n, s * bev.shape[0])


class InstanceFeatureGenerator(nn.Module):
    """GCNet context on ``F_C``, one CenterPoint head per modality, score filter, key samples.

    ``forward(F_L (B, C_L, H, W), F_C (B, C_C, H, W)) -> IFGOutput`` with
    ``I_L (N_L, S * C_L)`` and ``I_C (N_C, S * C_C)`` per sample. Proposal boxes
    are detached (the heads learn only from their own losses); the sampled
    features carry gradients into both maps.

    In eval mode the heads skip their dense regression maps (nothing needs them
    without the proposal losses) and decoding evaluates the regression at the
    top-k cells only: the same proposals for a sixth of the heads' convolutions
    (``convs > 1``) or the regression part of the single conv. Both heads are
    decoded together (:meth:`decode`).
    """

    def __init__(self, lidar_channels: int, camera_channels: int, cfg: DGFusionConfig, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.gamma = cfg.gamma
        self.key_samples = cfg.key_samples
        self.context = GlobalContext(camera_channels)
        self.lidar_head = CenterPointHead(lidar_channels, cfg, grid)
        self.camera_head = CenterPointHead(camera_channels, cfg, grid)

    @property
    def num_key_samples(self) -> int:
        return NUM_KEY_SAMPLES[self.key_samples]

    def forward(self, lidar_bev: torch.Tensor, camera_bev: torch.Tensor) -> IFGOutput:
        camera_context = self.context(camera_bev)
        dense = self.training  # the proposal losses need the dense regression maps
        lidar_preds = self.lidar_head(lidar_bev, dense_regression=dense)
        camera_preds = self.camera_head(camera_context, dense_regression=dense)
        lidar_props, camera_props = self.decode(lidar_preds, camera_preds)
        return IFGOutput(
            camera_context=camera_context,
            lidar_preds=lidar_preds,
            camera_preds=camera_preds,
            lidar=[self._instances(lidar_bev[b], p) for b, p in enumerate(lidar_props)],
            camera=[self._instances(camera_context[b], p) for b, p in enumerate(camera_props)],
        )

    def decode(
        self, lidar_preds: list[dict[str, torch.Tensor]], camera_preds: list[dict[str, torch.Tensor]]
    ) -> tuple[list[Proposals], list[Proposals]]:
        """Both heads' proposals with score >= gamma, decoded in one pass (:func:`decode_proposals`)."""
        lidar, camera = decode_proposals((self.lidar_head, self.camera_head), (lidar_preds, camera_preds), self.gamma)
        return lidar, camera

    def _instances(self, bev: torch.Tensor, proposals: Proposals) -> Instances:
        if len(proposals) == 0 and not torch.is_grad_enabled():  # no samples to take (and no graph to keep)
            features = bev.new_zeros((0, self.num_key_samples * bev.shape[0]))
        else:
            features = instance_features(bev, proposals.boxes, self.key_samples, self.grid)
        return Instances(features, proposals.boxes, proposals.scores, proposals.labels)
