"""The IGPE four-neighbour scatter (`dgfusion.ops.four_neighbour_scatter`) and its backward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgfusion import ops
from dgfusion.ops import instance


def loop_reference(bev, rows, cols, features, weights):
    """Paper Algorithm 2 as plain loops, in float64."""
    out = np.array(bev, np.float64)
    c, h, w = out.shape
    for k in range(len(rows)):
        r0, c0 = math.floor(rows[k]), math.floor(cols[k])
        for r, cc in ((r0, c0), (r0 + 1, c0), (r0, c0 + 1), (r0 + 1, c0 + 1)):
            if 0 <= r < h and 0 <= cc < w:
                out[:, r, cc] += weights[k] * np.asarray(features[k], np.float64)
    return out


def inputs(rng, c, h, w, k, dtype=np.float32):
    """Centres from one cell before the map to one cell past it, some exactly on cell corners."""
    rows = rng.uniform(-1.5, h + 0.5, k)
    cols = rng.uniform(-1.5, w + 0.5, k)
    rows[::5] = np.floor(rows[::5])
    return (
        rng.normal(size=(c, h, w)).astype(dtype),
        rows,
        cols,
        rng.normal(size=(k, c)).astype(dtype),
        rng.uniform(0.0, 1.0, k).astype(dtype),
    )


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_loop_reference(seed, dtype):
    rng = np.random.default_rng(seed)
    c, h, w = rng.integers(1, 20), rng.integers(1, 9), rng.integers(1, 9)
    # Sparse (few features) and dense (many features per cell) paths.
    for k in (int(rng.integers(0, 6)), int(4 * h * w)):
        args = inputs(rng, int(c), int(h), int(w), k, dtype)
        got = ops.four_neighbour_scatter(*args)
        assert isinstance(got, np.ndarray) and got.dtype == dtype and got.shape == args[0].shape
        tol = 1e-12 if dtype == np.float64 else 1e-5
        np.testing.assert_allclose(got, loop_reference(*args), rtol=tol, atol=tol)


def test_hand_computed_corner_and_edges():
    bev = np.zeros((2, 3, 4), np.float32)
    features = np.array([[1.0, 10.0], [2.0, 20.0], [4.0, 40.0]], np.float32)
    weights = np.array([1.0, 0.5, 1.0], np.float32)
    # (0.5, 0.5): four cells; (2.2, 3.7): only (2, 3) is inside; (-0.5, -0.5): only (0, 0).
    out = ops.four_neighbour_scatter(bev, [0.5, 2.2, -0.5], [0.5, 3.7, -0.5], features, weights)
    want = np.zeros((2, 3, 4), np.float32)
    want[:, 0:2, 0:2] += features[0][:, None, None]
    want[:, 2, 3] += 0.5 * features[1]
    want[:, 0, 0] += features[2]
    np.testing.assert_array_equal(out, want)
    assert not np.shares_memory(out, bev) and (bev == 0).all()


def torch_inputs(seed, c=3, h=4, w=5, k=7, requires_grad=True):
    rng = np.random.default_rng(seed)
    bev, rows, cols, f, wt = inputs(rng, c, h, w, k, np.float64)
    t = lambda a, g: torch.tensor(a, dtype=torch.float64, requires_grad=g)  # noqa: E731
    return t(bev, requires_grad), t(rows, False), t(cols, False), t(f, requires_grad), t(wt, requires_grad)


@pytest.mark.parametrize("k", [7, 90])
def test_gradcheck_float64(k):
    bev, rows, cols, f, w = torch_inputs(0, k=k)
    fn = lambda b, ff, ww: ops.four_neighbour_scatter(b, rows, cols, ff, ww)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (bev, f, w))


def test_backward_matches_autograd_of_a_torch_reference():
    bev, rows, cols, f, w = torch_inputs(1, c=6, h=5, w=4, k=40)
    grad = torch.randn(bev.shape, dtype=torch.float64)
    ops.four_neighbour_scatter(bev, rows, cols, f, w).backward(grad)
    ours = (bev.grad.clone(), f.grad.clone(), w.grad.clone())
    for t in (bev, f, w):
        t.grad = None
    c, h, ww = bev.shape
    out = bev.clone()
    for k in range(len(rows)):
        r0, c0 = math.floor(rows[k]), math.floor(cols[k])
        for r, cc in ((r0, c0), (r0 + 1, c0), (r0, c0 + 1), (r0 + 1, c0 + 1)):
            if 0 <= r < h and 0 <= cc < ww:
                out[:, r, cc] = out[:, r, cc] + w[k] * f[k]
    out.backward(grad)
    for a, b in zip(ours, (bev.grad, f.grad, w.grad)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_opcheck_custom_op():
    bev, rows, cols, f, w = torch_inputs(2)
    torch.library.opcheck(torch.ops.dgfusion.four_neighbour_scatter.default, (bev, rows, cols, f, w))


def test_torch_in_torch_out_and_dtypes():
    rng = np.random.default_rng(4)
    args = inputs(rng, 5, 6, 7, 30)
    want = ops.four_neighbour_scatter(*args)
    for dtype in (torch.float32, torch.float64, torch.bfloat16):
        t = [torch.from_numpy(np.asarray(a)) for a in args]
        t[0], t[3], t[4] = t[0].to(dtype), t[3].to(dtype), t[4].to(dtype)
        out = ops.four_neighbour_scatter(*t)
        assert isinstance(out, torch.Tensor) and out.dtype == dtype and out.shape == (5, 6, 7)
        tol = 0.1 if dtype == torch.bfloat16 else 1e-5
        np.testing.assert_allclose(out.float().numpy(), want, rtol=tol, atol=tol)
    # Mixed numpy/torch arguments give torch; rows given as float32 tensors work.
    out = ops.four_neighbour_scatter(torch.from_numpy(args[0]), torch.tensor(args[1], dtype=torch.float32), args[2], args[3], args[4])
    assert isinstance(out, torch.Tensor)


def test_device_path_matches_kernel():
    """The torch-op path that CUDA tensors take, run here on the CPU."""
    bev, rows, cols, f, w = torch_inputs(3, c=4, h=6, w=5, k=50, requires_grad=False)
    plan = instance._cell_plan(rows, cols, 6, 5)
    torch.testing.assert_close(instance.scatter_with_plan(bev, plan, f, w), ops.four_neighbour_scatter(bev, rows, cols, f, w))
    grad = torch.randn(bev.shape, dtype=torch.float64)
    gf, gw = instance.scatter_backward_with_plan(grad, plan, f, w)
    f2, w2 = f.clone().requires_grad_(True), w.clone().requires_grad_(True)
    ops.four_neighbour_scatter(bev, rows, cols, f2, w2).backward(grad)
    torch.testing.assert_close(gf, f2.grad)
    torch.testing.assert_close(gw, w2.grad)


def test_cell_plan_matches_floor_rule():
    rows = torch.tensor([0.5, 2.0, -0.5, 2.999, -2.0])
    cols = torch.tensor([1.2, 3.99, 0.0, 0.0, 0.0])
    plan = instance._cell_plan(rows, cols, 3, 4)
    want = [[1, 5, 2, 6], [11, -1, -1, -1], [-1, 0, -1, 1], [8, -1, 9, -1], [-1, -1, -1, -1]]
    assert plan.tolist() == want


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_map_stays_on_device():
    bev, rows, cols, f, w = (t.detach().cuda().requires_grad_(t.requires_grad) for t in torch_inputs(5))
    out = ops.four_neighbour_scatter(bev, rows, cols, f, w)
    assert out.is_cuda
    want = ops.four_neighbour_scatter(*(t.detach().cpu() for t in (bev, rows, cols, f, w)))
    torch.testing.assert_close(out.detach().cpu(), want)
    out.sum().backward()
    assert bev.grad.is_cuda and f.grad.is_cuda and w.grad.is_cuda


def test_non_finite_centres_are_errors():
    bev, rows, cols, f, w = inputs(np.random.default_rng(0), 2, 3, 3, 2)
    rows[1] = np.nan
    with pytest.raises(ValueError, match="rows"):
        ops.four_neighbour_scatter(bev, rows, cols, f, w)
    rows[1], cols[0] = 0.0, np.inf
    with pytest.raises(ValueError, match="cols"):
        ops.four_neighbour_scatter(torch.from_numpy(bev), rows, cols, f, w)
    # Far away but finite: skipped.
    cols[0] = 1e30
    np.testing.assert_allclose(ops.four_neighbour_scatter(bev, rows, cols, f, w), loop_reference(bev, rows, [-5.0, cols[1]], f, w), rtol=1e-6)


def test_shape_errors_name_the_argument():
    bev, rows, cols, f, w = inputs(np.random.default_rng(0), 3, 4, 4, 5)
    with pytest.raises(ValueError, match="features"):
        ops.four_neighbour_scatter(bev, rows, cols, f[:, :2], w)
    with pytest.raises(ValueError, match="features"):
        ops.four_neighbour_scatter(bev, rows, cols, f[:4], w)
    with pytest.raises(ValueError, match="weights"):
        ops.four_neighbour_scatter(bev, rows, cols, f, w[:3])
    with pytest.raises(ValueError, match="cols"):
        ops.four_neighbour_scatter(bev, rows, cols[:4], f, w)
    with pytest.raises(ValueError, match="bev"):
        ops.four_neighbour_scatter(bev[0], rows, cols, f, w)
    with pytest.raises(ValueError, match="features"):
        ops.four_neighbour_scatter(torch.from_numpy(bev), rows, cols, torch.from_numpy(f[:, :2]), w)
    # Tensor path: what is not a real-valued array is a TypeError naming it.
    t = torch.from_numpy(bev)
    with pytest.raises(TypeError, match="features"):
        ops.four_neighbour_scatter(t, rows, cols, [["a"] * 3] * 5, w)
    with pytest.raises(TypeError, match="rows"):
        ops.four_neighbour_scatter(t, torch.from_numpy(rows).to(torch.complex64), cols, f, w)


def test_empty_inputs_give_a_copy():
    bev = np.random.default_rng(0).normal(size=(3, 4, 5)).astype(np.float32)
    out = ops.four_neighbour_scatter(bev, [], [], np.zeros((0, 3), np.float32), [])
    np.testing.assert_array_equal(out, bev)
    assert not np.shares_memory(out, bev)
    t = torch.from_numpy(bev).requires_grad_(True)
    out = ops.four_neighbour_scatter(t, torch.zeros(0), torch.zeros(0), torch.zeros(0, 3), torch.zeros(0))
    out.sum().backward()
    torch.testing.assert_close(t.grad, torch.ones_like(t))
    empty_map = np.zeros((0, 4, 5), np.float32)
    assert ops.four_neighbour_scatter(empty_map, [1.0], [1.0], np.zeros((1, 0), np.float32), [1.0]).shape == (0, 4, 5)


def test_large_maps_reuse_freed_memory_never_live_memory():
    args = inputs(np.random.default_rng(3), 64, 128, 128, 300)  # a 4 MB map: its buffer is recycled
    first = ops.four_neighbour_scatter(*args)
    second = ops.four_neighbour_scatter(*args)
    assert not np.shares_memory(first, second)
    np.testing.assert_allclose(first, loop_reference(*args), rtol=1e-5, atol=1e-5)
    address = first.ctypes.data
    del first
    third = ops.four_neighbour_scatter(*args)
    assert third.ctypes.data == address
    np.testing.assert_array_equal(third, second)


def test_thread_count_invariance():
    """Dense enough for the parallel channel blocks and feature chunks; bit-identical."""
    rng = np.random.default_rng(9)
    bev, rows, cols, f, w = inputs(rng, 40, 30, 30, 6000)
    grad = rng.normal(size=bev.shape).astype(np.float32)
    before = ops.get_num_threads()
    results = []
    try:
        for n in (1, 3):
            ops.set_num_threads(n)
            ft, wt = torch.from_numpy(f).requires_grad_(True), torch.from_numpy(w).requires_grad_(True)
            out = ops.four_neighbour_scatter(torch.from_numpy(bev), torch.from_numpy(rows), torch.from_numpy(cols), ft, wt)
            out.backward(torch.from_numpy(grad))
            results.append([out.detach().numpy().tobytes(), ft.grad.numpy().tobytes(), wt.grad.numpy().tobytes()])
    finally:
        ops.set_num_threads(before)
    assert results[0] == results[1]
