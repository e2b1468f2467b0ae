"""Key samples (`dgfusion.ops.bilinear_sample`) against torch's grid_sample, and IFG's use of them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dgfusion import ops
from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.ifg import sample_bev


def grid_sample_reference(bev: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """grid_sample (bilinear, zeros, align_corners=False) in float64 at continuous cells."""
    c, h, w = bev.shape
    g = torch.stack((2 * cols / w - 1, 2 * rows / h - 1), dim=-1).view(1, 1, -1, 2).double()
    return F.grid_sample(bev[None].double(), g, mode="bilinear", padding_mode="zeros", align_corners=False).view(c, -1).t()


@pytest.mark.parametrize("channels_last", [False, True])
def test_equals_grid_sample_inside_at_edges_and_outside(channels_last):
    gen = torch.Generator().manual_seed(int(channels_last))
    bev = torch.randn(1, 7, 9, 11, generator=gen)
    if channels_last:
        bev = bev.contiguous(memory_format=torch.channels_last)
    bev = bev[0]
    rows = torch.cat((torch.rand(200, generator=gen, dtype=torch.float64) * 12 - 1.5, torch.tensor([0.0, 9.0, 0.5, 8.5, -3.0])))
    cols = torch.cat((torch.rand(200, generator=gen, dtype=torch.float64) * 14 - 1.5, torch.tensor([0.0, 11.0, 0.5, 10.5, 4.0])))
    got = ops.bilinear_sample(bev, rows, cols)
    assert got.shape == (205, 7) and got.dtype == torch.float32
    torch.testing.assert_close(got.double(), grid_sample_reference(bev, rows, cols), rtol=0, atol=1e-5)
    # Cell centres return the cell itself; far outside, zeros.
    assert torch.equal(ops.bilinear_sample(bev, torch.tensor([2.5]), torch.tensor([3.5]))[0], bev[:, 2, 3])
    assert not ops.bilinear_sample(bev, torch.tensor([-3.0]), torch.tensor([4.0])).any()


def test_numpy_in_numpy_out_and_bad_input():
    bev = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    out = ops.bilinear_sample(bev, [1.5], [0.5])
    assert isinstance(out, np.ndarray) and out.tolist() == [[4.0, 16.0]]
    with pytest.raises(ValueError, match="rows"):
        ops.bilinear_sample(bev, [np.nan], [0.5])
    with pytest.raises(ValueError, match="cols"):
        ops.bilinear_sample(bev, [0.5], [0.5, 1.0])
    with pytest.raises(ValueError, match="bev"):
        ops.bilinear_sample(bev[0], [0.5], [0.5])
    with pytest.raises(ValueError, match="rows"):
        ops.bilinear_sample(bev, np.zeros((2, 3)), np.zeros(6))  # not flattened silently
    assert ops.bilinear_sample(bev, [], []).shape == (0, 2)


def test_ifg_key_samples_take_the_same_values_with_and_without_autograd():
    grid = BevGrid(x_min=-8.0, y_min=-6.0, x_max=8.0, y_max=6.0, cell=0.5)
    gen = torch.Generator().manual_seed(2)
    for bev in (torch.randn(5, 24, 32, generator=gen), torch.randn(1, 5, 24, 32, generator=gen).contiguous(memory_format=torch.channels_last)[0]):
        xy = (torch.rand(40, 2, generator=gen) - 0.5) * torch.tensor([18.0, 14.0])
        with torch.no_grad():
            fast = sample_bev(bev, xy, grid)  # the Rust path
        leaf = bev.clone().requires_grad_(True)
        slow = sample_bev(leaf, xy, grid)  # grid_sample, differentiable
        assert slow.requires_grad and not fast.requires_grad
        torch.testing.assert_close(fast, slow.detach(), rtol=0, atol=1e-5)


@pytest.mark.parametrize("strategy", ["center", "center_midpoints", "center_vertices", "center_vertices_midpoints"])
def test_key_points_and_cells_agree_for_numpy_and_torch(strategy):
    from dgfusion.models.dgfusion.ifg import key_sample_points

    boxes = torch.tensor([[1.0, -2.0, 0.3, 4.0, 2.0, 1.5, 0.7, 0.0, 0.0], [-3.0, 5.0, 0.0, 0.8, 0.6, 1.7, -2.9, 1.0, 1.0]], dtype=torch.float64)
    want = key_sample_points(boxes, strategy)
    got = key_sample_points(boxes.numpy(), strategy)
    assert isinstance(got, np.ndarray) and got.shape == tuple(want.shape)
    np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-12)
    grid = BevGrid(x_min=-8.0, y_min=-6.0, x_max=8.0, y_max=6.0, cell=0.5)
    np.testing.assert_allclose(grid.to_cell(got), grid.to_cell(want).numpy(), rtol=0, atol=1e-12)
