"""The one BEV cell convention (the paper's Absl_to_Rela) and the class list."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dgfusion.conventions import CLASS_NAMES, BevGrid


def test_class_order_is_openpcdet_order():
    assert CLASS_NAMES == (
        "car", "truck", "construction_vehicle", "bus", "trailer",
        "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
    )


def test_cell_conversion_by_hand():
    grid = BevGrid.from_range([-54, -54, -5, 54, 54, 3], 0.075, 8)
    assert grid.cell == 0.6 and (grid.height, grid.width) == (180, 180)
    rc = grid.to_cell(torch.tensor([[-54.0, -54.0], [0.0, 0.3], [53.7, -53.4]]))
    torch.testing.assert_close(rc, torch.tensor([[0.0, 0.0], [90.5, 90.0], [1.0, 179.5]]))
    torch.testing.assert_close(grid.to_metric(rc), torch.tensor([[-54.0, -54.0], [0.0, 0.3], [53.7, -53.4]]))


def test_grid_sample_reads_the_cell_at_its_centre():
    grid = BevGrid(x_min=-4.0, y_min=-2.0, x_max=4.0, y_max=2.0, cell=1.0)  # 4 rows x 8 cols
    bev = torch.arange(32, dtype=torch.float32).reshape(1, 1, 4, 8)
    # centre of cell (row 2, col 5) is x = -4 + 5.5, y = -2 + 2.5
    xy = torch.tensor([[[[1.5, 0.5]]]])
    value = F.grid_sample(bev, grid.to_grid_sample(xy), align_corners=False)
    assert value.item() == bev[0, 0, 2, 5].item()
