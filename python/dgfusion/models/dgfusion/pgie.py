"""PGIE, Point-guide-Image Enhancement (the paper's Algorithm 1), vectorised."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.dipm import SampleMatches
from dgfusion.models.dgfusion.ifg import Instances, sample_bev


@dataclass
class PGIEOutput:
    """``camera_bev``: ``F_C^Enh (B, C_C, H, W)``; for the cosine loss, per EIP pair of the
    batch: ``eip_lidar (N_E, C_C)`` the squeezed LiDAR instances and ``eip_camera (N_E, C_C)``
    the camera instances' centre-sample features."""

    camera_bev: torch.Tensor
    eip_lidar: torch.Tensor
    eip_camera: torch.Tensor


def add_at_cells(bev: torch.Tensor, batch: torch.Tensor, xy: torch.Tensor, values: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """``bev (B, C, H, W)`` with ``values (K, C)`` added at cell ``(floor(row), floor(col))`` of
    the metric points ``xy (K, 2)`` of samples ``batch (K,)``; points outside the map are
    skipped, contributions to one cell accumulate. Out of place and differentiable."""
    _, channels, height, width = bev.shape
    rc = grid.to_cell(xy).floor().long()
    rows, cols = rc[:, 0], rc[:, 1]
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    index = (
        batch[inside].unsqueeze(1),
        torch.arange(channels, device=bev.device).unsqueeze(0),
        rows[inside].unsqueeze(1),
        cols[inside].unsqueeze(1),
    )
    return bev.index_put(index, values[inside].to(bev.dtype), accumulate=True)


class PGIE(nn.Module):
    """Enhances ``F_C`` with the easy LiDAR instance of every EIP and C-HIP pair.

    For a pair (LiDAR instance ``l``, camera instance ``c``): ``gs`` = bilinear sample
    of ``F_C`` at the camera instance's centre, ``F_C^Enh[floor(row), floor(col)] +=
    gs * Point_Squeeze(I_L[l])``. As in Algorithm 1, ``gs`` is read from the original
    ``F_C`` for the EIP and the C-HIP pairs alike (both loops sample clones of ``F_C``),
    so both sets are applied in one scatter; contributions to a cell accumulate
    (line 8 writes ``F_C + ...``, line 16 ``F_C^Enh + ...``: we read both as
    accumulating into ``F_C^Enh``).

    For ``L_Cos`` (the paper's ``cos(I_L^i, I_C^i)`` over EIP pairs, whose widths
    ``S * C_L`` and ``S * C_C`` differ) the output carries the two ``C_C``-wide vectors
    PGIE brings together: ``Point_Squeeze(I_L^i)`` and the camera instance's
    centre-sample feature ``I_C^i[:C_C]``. The loss thus pulls the squeezed LiDAR
    instance towards the camera instance (a modality-invariant representation) and
    trains Point_Squeeze even when the products land on few cells.
    """

    def __init__(self, lidar_width: int, camera_channels: int, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.point_squeeze = nn.Linear(lidar_width, camera_channels)

    def forward(
        self, camera_bev: torch.Tensor, lidar: list[Instances], camera: list[Instances], matches: list[SampleMatches]
    ) -> PGIEOutput:
        """``camera_bev (B, C_C, H, W)``, per-sample instances and matches -> :class:`PGIEOutput`."""
        device = camera_bev.device
        channels = camera_bev.shape[1]
        if all(len(m.eip) + len(m.c_hip) == 0 for m in matches):
            squeezed = self.point_squeeze(lidar[0].features[:0])
            return PGIEOutput(unchanged_map(camera_bev, squeezed), squeezed, camera[0].features[:0, :channels])
        lidar_feats, camera_xy, samples, is_eip, gs, eip_camera = [], [], [], [], [], []
        for b, (li, ci, m) in enumerate(zip(lidar, camera, matches)):
            eip, c_hip = m.eip.to(device), m.c_hip.to(device)
            lidar_idx = torch.cat((eip[:, 0], c_hip[:, 1]))
            camera_idx = torch.cat((eip[:, 1], c_hip[:, 0]))
            xy = ci.centres[camera_idx]
            lidar_feats.append(li.features[lidar_idx])
            camera_xy.append(xy)
            samples.append(torch.full_like(lidar_idx, b))
            is_eip.append(torch.arange(lidar_idx.shape[0], device=device) < eip.shape[0])
            gs.append(sample_bev(camera_bev[b], xy, self.grid))
            eip_camera.append(ci.features[eip[:, 1], :channels])
        squeezed = self.point_squeeze(torch.cat(lidar_feats))
        enhanced = add_at_cells(camera_bev, torch.cat(samples), torch.cat(camera_xy), torch.cat(gs) * squeezed, self.grid)
        return PGIEOutput(enhanced, squeezed[torch.cat(is_eip)], torch.cat(eip_camera))


def unchanged_map(bev: torch.Tensor, empty: torch.Tensor) -> torch.Tensor:
    """``bev`` when there is nothing to add; with autograd on, ``bev + empty.sum()`` (adds 0) so
    that the layer that made the empty ``empty`` stays in the graph (DDP sees it used)."""
    return bev + empty.sum().to(bev.dtype) if torch.is_grad_enabled() else bev
