"""IGPE, Image-guide-Point Enhancement (the paper's Algorithm 2)."""

from __future__ import annotations

import torch
from torch import nn

from dgfusion import ops
from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.dipm import SampleMatches
from dgfusion.models.dgfusion.ifg import Instances
from dgfusion.models.dgfusion.pgie import unchanged_map


def distance_weights(distances: torch.Tensor) -> torch.Tensor:
    """``w = 1 - (d - min d) / (max d - min d)`` over ``distances (K,)``; all ones when max == min."""
    if distances.numel() == 0:
        return distances
    low = distances.min()
    spread = distances.max() - low
    # torch.where instead of an ``if`` keeps the GPU from syncing and the gradient finite.
    safe = torch.where(spread > 0, spread, torch.ones_like(spread))
    return torch.where(spread > 0, 1 - (distances - low) / safe, torch.ones_like(distances))


class IGPE(nn.Module):
    """Enhances ``F_L`` with the easy camera instance of every L-HIP pair.

    For a pair (hard LiDAR instance ``l``, easy camera instance ``c``):
    ``e = Point_Excitation(I_C[c])`` (camera instance width -> ``C_L``),
    ``d = ||I_L[l, :C_L] - e||_2``, ``w`` from :func:`distance_weights` over the pairs
    of the sample, and ``w * e`` added to ``F_L`` at the four cells around the LiDAR
    instance's centre via :func:`dgfusion.ops.four_neighbour_scatter`.

    Width choice: the paper gives instances a width of ``C_L`` while IFG concatenates
    ``S`` key samples (``S * C_L``). Point_Excitation maps to ``C_L`` because its
    output is what gets added to the ``C_L``-channel map; the distance then compares it
    with the LiDAR instance's centre-sample feature ``I_L[l, :C_L]`` (the ``C_L``-wide
    part that sits at the cells being enhanced), so no second projection is needed.
    """

    def __init__(self, camera_width: int, lidar_channels: int, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.point_excitation = nn.Linear(camera_width, lidar_channels)

    def forward(
        self, lidar_bev: torch.Tensor, lidar: list[Instances], camera: list[Instances], matches: list[SampleMatches]
    ) -> torch.Tensor:
        """``lidar_bev (B, C_L, H, W)``, per-sample instances and matches -> ``F_L^Enh (B, C_L, H, W)``."""
        device = lidar_bev.device
        channels = lidar_bev.shape[1]
        pairs = [m.l_hip.to(device) for m in matches]
        excited = self.point_excitation(torch.cat([ci.features[p[:, 1]] for ci, p in zip(camera, pairs)]))
        if excited.shape[0] == 0:
            return unchanged_map(lidar_bev, excited)
        excited = excited.split([p.shape[0] for p in pairs])
        out = []
        for b, (li, p, e) in enumerate(zip(lidar, pairs, excited)):
            if p.shape[0] == 0:
                out.append(lidar_bev[b])
                continue
            d = torch.linalg.vector_norm(li.features[p[:, 0], :channels] - e, dim=1)
            rc = self.grid.to_cell(li.centres[p[:, 0]])
            out.append(ops.four_neighbour_scatter(lidar_bev[b], rc[:, 0], rc[:, 1], e.to(lidar_bev.dtype), distance_weights(d)))
        return torch.stack(out)
