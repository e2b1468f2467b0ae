"""The project's conventions, each defined once.

Boxes: ``(x, y, z, dx, dy, dz, yaw[, vx, vy])`` float32 in the LiDAR frame, z at
the box centre, ``dx`` along the heading, yaw counter-clockwise from +x. The LiDAR
frame is nuScenes' ``LIDAR_TOP``: x to the vehicle's right, y forward, z up (its
``lidar2ego`` turns it by -90 degrees about z into the ego frame, x forward).
Conversion to nuScenes (``wlh``, quaternions, global frame) happens only at the
data and evaluation edges.

Classes: label index 0-9 in the OpenPCDet / mmdetection3d order below; ``-1``
marks a category outside the 10 detection classes.

BEV grid: ``(row, col) = ((y - y_min) / cell, (x - x_min) / cell)`` with
``cell = voxel_size * output_stride``; :class:`BevGrid` owns the conversion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

CLASS_NAMES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
NUM_CLASSES = len(CLASS_NAMES)
CLASS_TO_LABEL: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}

# Column indices of the 9-dim box layout.
BOX_DIM = 9
X, Y, Z, DX, DY, DZ, YAW, VX, VY = range(BOX_DIM)

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


@dataclass(frozen=True)
class BevGrid:
    """The BEV feature grid: metric extent and cell size.

    ``cell = voxel_size_xy * output_stride``; the map has ``H = (y_max - y_min) / cell``
    rows and ``W = (x_max - x_min) / cell`` columns. Row 0 is ``y_min``, column 0
    is ``x_min``; a cell's index is the floor of its continuous coordinate.
    """

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    cell: float

    @classmethod
    def from_range(cls, point_cloud_range, voxel_size_xy: float, output_stride: int) -> "BevGrid":
        x_min, y_min, _, x_max, y_max, _ = (float(v) for v in point_cloud_range)
        return cls(x_min, y_min, x_max, y_max, float(voxel_size_xy) * int(output_stride))

    @property
    def height(self) -> int:
        return int(round((self.y_max - self.y_min) / self.cell))

    @property
    def width(self) -> int:
        return int(round((self.x_max - self.x_min) / self.cell))

    def to_cell(self, xy: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Metric ``(..., 2)`` points ``(x, y)`` -> continuous ``(..., 2)`` cells ``(row, col)``
        (a tensor or, for a numpy array, an array).

        This is the paper's Absl_to_Rela. Cell ``(r, c)`` covers
        ``[r, r + 1) x [c, c + 1)``; its centre is ``(r + 0.5, c + 0.5)``.
        """
        row = (xy[..., 1] - self.y_min) / self.cell
        col = (xy[..., 0] - self.x_min) / self.cell
        return (np.stack if isinstance(xy, np.ndarray) else torch.stack)((row, col), -1)

    def to_metric(self, rc: torch.Tensor) -> torch.Tensor:
        """Continuous ``(..., 2)`` cells ``(row, col)`` -> metric ``(..., 2)`` points ``(x, y)``."""
        x = rc[..., 1] * self.cell + self.x_min
        y = rc[..., 0] * self.cell + self.y_min
        return torch.stack((x, y), dim=-1)

    def to_grid_sample(self, xy: torch.Tensor) -> torch.Tensor:
        """Metric ``(..., 2)`` points -> ``grid_sample`` coordinates ``(..., 2)`` in [-1, 1].

        For ``align_corners=False``: -1 is the left/top edge of the map, so a
        continuous cell coordinate ``u`` maps to ``2 u / size - 1``; the returned
        last axis is ``(x_norm, y_norm)`` as ``grid_sample`` expects.
        """
        rc = self.to_cell(xy)
        gx = 2.0 * rc[..., 1] / self.width - 1.0
        gy = 2.0 * rc[..., 0] / self.height - 1.0
        return torch.stack((gx, gy), dim=-1)
