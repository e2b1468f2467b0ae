"""The voxelnet encoder trains on a CPU: spconv's backward through our loader, against dense conv3d."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("spconv")


def test_sparse_conv_gradients_on_the_cpu_equal_a_dense_convolution():
    from dgfusion.models.lidar.voxelnet import _spconv

    spconv = _spconv()
    torch.manual_seed(0)
    size, cin, cout = 6, 3, 4
    cells = torch.randperm(size**3)[:40]
    coords = torch.stack([cells // size**2, cells // size % size, cells % size], 1)
    feats = torch.rand(len(cells), cin, requires_grad=True)
    conv = spconv.SparseConv3d(cin, cout, 3, stride=1, padding=1, bias=False)
    sparse_in = spconv.SparseConvTensor(feats, torch.cat([torch.zeros(len(cells), 1, dtype=torch.long), coords], 1).int(),
                                        [size] * 3, 1)
    out = conv(sparse_in).dense()  # (1, cout, z, y, x)
    target = torch.rand_like(out)
    (out * target).sum().backward()

    # the same convolution dense: spconv 2.x weights are (out, kz, ky, kx, in)
    dense_in = torch.zeros(1, cin, size, size, size)
    feats_ref = feats.detach().clone().requires_grad_(True)
    weight_ref = conv.weight.detach().permute(0, 4, 1, 2, 3).clone().requires_grad_(True)
    dense_in = _scatter(dense_in, coords, feats_ref)
    ref = F.conv3d(dense_in, weight_ref, padding=1)
    (ref * target).sum().backward()

    # float32: spconv 2.3.8's float64 CPU kernels give wrong sums, float32 ones are exact to rounding
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(feats.grad, feats_ref.grad, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(conv.weight.grad.permute(0, 4, 1, 2, 3), weight_ref.grad, rtol=1e-5, atol=1e-5)


def _scatter(dense: torch.Tensor, coords: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """``dense (1, C, Z, Y, X)`` with ``feats (N, C)`` at ``coords (N, 3)`` (z, y, x), differentiably."""
    flat = dense.reshape(dense.shape[1], -1).T  # (Z*Y*X, C)
    z, y, x = coords.T
    index = (z * dense.shape[3] + y) * dense.shape[4] + x
    flat = flat.index_add(0, index, feats)
    return flat.T.reshape(dense.shape)
