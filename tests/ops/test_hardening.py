"""Issue 13's reproducers: inputs that crashed, aborted or panicked now raise a clean,
named Python exception (the same type for numpy and torch inputs), and a panic that
still happens at the binding edge is a ``RuntimeError`` naming the op."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dgfusion import _core, ops

UNIT = ([1, 1, 1], [0, 0, 0, 1, 1, 1])


def test_voxelize_output_numpy_cannot_describe_is_a_value_error():
    # Was a segfault: numpy refused the (0, 10**18, 4) output and its NULL was used.
    points = np.full((5, 4), 99, np.float32)  # all outside the range: no voxel
    with pytest.raises(ValueError, match=r"max_points_per_voxel: an array of shape \[1000000000000000000, 4\]"):
        ops.voxelize(points, *UNIT, 10**18, 100)
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        ops.voxelize(torch.from_numpy(points), *UNIT, 10**18, 100)
    # A huge slot count that fits gives no voxel, in an empty array of the right shape.
    voxels, coords, num = ops.voxelize(points, *UNIT, 2**50, 100)
    assert voxels.shape == (0, 2**50, 4) and coords.shape == (0, 3) and num.shape == (0,)


def test_bilinear_sample_too_large_for_memory_is_a_memory_error_with_its_size():
    # Was an abort: 200,000 samples of 200,000 channels asked for 160 GB infallibly.
    n = 200_000
    with pytest.raises(MemoryError, match=f"rows: cannot allocate {n * n * 4} bytes"):
        ops.bilinear_sample(np.zeros((n, 1, 1), np.float32), np.zeros(n), np.zeros(n))
    with pytest.raises(MemoryError, match="rows"):
        ops.bilinear_sample(torch.zeros(n, 1, 1), torch.zeros(n), torch.zeros(n))


def test_bilinear_sample_size_overflow_is_a_value_error():
    # Was a PanicException ("capacity overflow"): samples of 2**60 channels (an empty map).
    bev = np.zeros((2**60, 0, 1), np.float32)
    for m in (2, 16):  # 2**61 values overflow isize in bytes; 2**64 wraps usize
        with pytest.raises(ValueError, match="rows"):
            ops.bilinear_sample(bev, np.zeros(m), np.zeros(m))
    # No sample of that map is fine: (0, C).
    assert ops.bilinear_sample(bev, np.zeros(0), np.zeros(0)).shape == (0, 2**60)


def instances(n_lidar: int, n_camera: int):
    """Unit boxes at the origin: every LiDAR box overlaps camera box 0 with IoU 1."""
    box = np.array([[0, 0, 0, 1, 1, 1, 0]], np.float32)
    return np.repeat(box, n_lidar, 0), np.repeat(box, n_camera, 0)


def test_match_instances_checks_feature_rows_against_boxes():
    # Was an abort: 16 boxes with (0, 2**60) features; 16 * 2**60 wrapped to 0 values.
    lb, cb = instances(16, 2)
    labels_l, labels_c = np.zeros(16, np.int64), np.zeros(2, np.int64)
    wide = np.zeros((0, 2**60), np.float32)
    with pytest.raises(ValueError, match=r"lidar_features: expected 16 rows \(one per box of lidar_boxes\)"):
        ops.match_instances(lb, cb, wide, np.zeros((2, 4), np.float32), labels_l, labels_c)
    with pytest.raises(ValueError, match="camera_features: expected 2 rows"):
        ops.match_instances(lb, cb, np.zeros((16, 4), np.float32), np.zeros((3, 4), np.float32), labels_l, labels_c)
    with pytest.raises(ValueError, match="lidar_features: expected 16 rows"):
        ops.match_instances(*map(torch.from_numpy, (lb, cb, np.zeros((15, 4), np.float32), np.zeros((2, 4), np.float32), labels_l, labels_c)))
    # The binding checks the rows too (it is reachable without the wrapper).
    with pytest.raises(ValueError, match="lidar_features: expected 16 rows"):
        _core.match_instances(lb, cb, wide, np.zeros((2, 4), np.float32), labels_l, labels_c, 0.7, "cbgs")
    # Rows that match still pair every LiDAR box with camera box 0 (IoU 1).
    m = ops.match_instances(lb[:2], cb, np.ones((2, 4), np.float32), np.ones((2, 4), np.float32), labels_l[:2], labels_c)
    assert m.eip.tolist() == [[0, 0]] and m.eip_iou.tolist() == [1.0]


def test_voxelisation_size_products_that_wrap_are_value_errors():
    # Were PanicExceptions: a size product wrapped to 0 and reached par_chunks(0).
    with pytest.raises(ValueError, match="points: 4503599627370496 feature columns are too many"):
        ops.dynamic_voxelize(np.zeros((0, 2**52), np.float32), *UNIT)
    with pytest.raises(ValueError, match="points"):
        ops.voxelize(np.zeros((0, 2**52), np.float32), *UNIT, 1, 10)
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        ops.voxelize(np.zeros((0, 3), np.float32), *UNIT, 2**62, 0)
    # 2**53 slots of 4 features: 2**55 values fit numpy, but the fill's chunks of 2048
    # voxels (2**66 values) would wrap; all points outside, so no voxel is allocated.
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        ops.voxelize(np.full((3, 4), 99, np.float32), *UNIT, 2**53, 10)


def test_scatter_torch_path_raises_the_numpy_paths_value_error():
    # Was torch's RuntimeError ("shape '[0]' is invalid for input of size 3").
    args = (np.zeros((2, 4, 4), np.float32), np.zeros(0), np.zeros(3), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    with pytest.raises(ValueError, match=r"cols: expected shape \(0,\) like rows, got \(3,\)"):
        ops.four_neighbour_scatter(*args)
    with pytest.raises(ValueError, match=r"cols: expected shape \(0,\) like rows, got \(3,\)"):
        ops.four_neighbour_scatter(torch.zeros(2, 4, 4), torch.zeros(0), torch.zeros(3), torch.zeros(0, 2), torch.zeros(0))


def test_scatter_converts_integer_maps_alike_on_both_paths():
    bev = np.arange(8, dtype=np.int64).reshape(2, 2, 2)
    rows, cols, f, w = np.array([0.5]), np.array([0.5]), np.ones((1, 2)), np.ones(1)
    expected = bev.astype(np.float32) + 1  # every cell of the 2 x 2 map gets w * f = 1
    np.testing.assert_array_equal(ops.four_neighbour_scatter(bev, rows, cols, f, w), expected)
    out = ops.four_neighbour_scatter(torch.from_numpy(bev), torch.from_numpy(rows), torch.from_numpy(cols), torch.from_numpy(f), torch.from_numpy(w))
    assert out.dtype == torch.float32
    np.testing.assert_array_equal(out.numpy(), expected)


def test_a_panic_at_the_binding_edge_is_a_runtime_error_naming_the_op():
    # On the calling thread and inside a job of the kernels' rayon pool.
    for in_pool in (False, True):
        with pytest.raises(RuntimeError, match=r"_panic_probe: internal error \(Rust panic: probe\)"):
            _core._panic_probe(in_pool)
    # The pool still works afterwards.
    assert ops.boxes_iou_bev(np.array([[0, 0, 0, 2, 2, 1, 0]], np.float32), np.array([[1, 0, 0, 2, 2, 1, 0]], np.float32)).tolist() == [[pytest.approx(1 / 3)]]


def test_heatmap_peaks_of_a_huge_batch_of_empty_maps_is_empty_at_once():
    # A group size per map was a Python list of 2**40 entries (a MemoryError, or gigabytes).
    p = ops.heatmap_peaks(np.zeros((2**40, 0, 3), np.float32), 3, 5)
    assert p.logits.shape == p.channels.shape == p.cells.shape == (2**40, 0)
    p = ops.heatmap_peaks(torch.zeros(2**20, 2, 0, 3), 3, 5, groups=[1, 1])
    assert p.logits.shape == (2**20, 2, 0) and isinstance(p.logits, torch.Tensor)
    with pytest.raises(ValueError, match="kernel"):  # the arguments are still checked
        ops.heatmap_peaks(np.zeros((2**40, 0, 3), np.float32), 2, 5)
