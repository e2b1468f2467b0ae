"""Point-cloud and box geometry on the Rust core: voxelisation, rotated IoU, NMS.

numpy in gives numpy out; a torch tensor in gives a tensor out on the input's
device (the kernels run on the CPU). Inputs of any real dtype and memory layout
are converted once to C-contiguous ``float32``. Boxes are rows
``(x, y, z, dx, dy, dz, yaw, ...)`` (z at the centre, ``dx`` along the heading,
yaw counter-clockwise from +x); extra columns are ignored.

Every op gives bit-identical output for any :func:`set_num_threads` value.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dgfusion import _core
from dgfusion.ops._convert import as_array, as_count, as_real, device_of, is_torch, like

__all__ = [
    "boxes_iou_3d",
    "boxes_iou_bev",
    "boxes_iou_bev_aligned",
    "circle_nms",
    "dynamic_voxelize",
    "get_num_threads",
    "nms_bev",
    "set_num_threads",
    "voxelize",
]


def _vector(value: Any, name: str, length: int) -> list[float]:
    """``value`` as ``length`` finite floats (``ValueError`` naming ``name`` otherwise)."""
    arr = as_array(value, name, dtype=np.float64).reshape(-1)
    if arr.shape[0] != length:
        raise ValueError(f"{name}: expected {length} values, got {arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr.tolist()


def _grid(voxel_size: Any, point_cloud_range: Any) -> tuple[list[float], list[float]]:
    size = _vector(voxel_size, "voxel_size", 3)
    if min(size) <= 0:
        raise ValueError(f"voxel_size: expected 3 values > 0, got {size}")
    rng = _vector(point_cloud_range, "point_cloud_range", 6)
    if any(rng[k] >= rng[k + 3] for k in range(3)):
        raise ValueError(
            f"point_cloud_range: expected (x_min, y_min, z_min, x_max, y_max, z_max) with min < max, got {rng}"
        )
    return size, rng


def _boxes(value: Any, name: str) -> np.ndarray:
    return as_array(value, name, ndim=2, min_cols=7)


def _scores(value: Any, n: int, boxes_name: str) -> np.ndarray:
    scores = as_array(value, "scores", ndim=1)
    if scores.shape[0] != n:
        raise ValueError(f"scores: expected one score per row of {boxes_name} ({n}), got {scores.shape[0]}")
    if np.isnan(scores).any():
        raise ValueError("scores: expected no NaN scores")
    return scores


def voxelize(
    points: Any,
    voxel_size: Any,
    point_cloud_range: Any,
    max_points_per_voxel: int,
    max_voxels: int,
):
    """Hard voxelisation with the semantics of spconv 2.x ``PointToVoxel`` (CPU).

    Grid size per axis ``round((max - min) / voxel_size)``; a point's cell is
    ``floor((p - min) / voxel_size)`` in float32 and the point is dropped when any
    index is outside the grid (non-finite x, y or z included). Voxels are numbered
    in the order of their first point; once ``max_voxels`` exist, points opening a
    new voxel are dropped but later points still fill existing voxels. A voxel keeps
    its first ``max_points_per_voxel`` points in input order; empty slots are zero.
    The working memory (about 10 MB for a 300,000-point sweep) is kept for the next call,
    and so is the memory of a freed ``voxels`` array of 4 MB or more (at most 4 buffers,
    256 MB, per dtype): a later call reuses it instead of faulting fresh pages in, which
    cost more than the voxelisation itself for outputs glibc maps afresh (32 MB and more).

    Args:
        points: ``(N, F)``, ``F >= 3``, columns ``x, y, z, ...``.
        voxel_size: ``(vx, vy, vz)`` metres, each > 0.
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``, min < max.
        max_points_per_voxel: ``P >= 1``.
        max_voxels: ``>= 0``.

    Returns:
        ``voxels (M, P, F) float32``, ``coords (M, 3) int32`` as ``(z, y, x)``,
        ``num_points (M,) int32``.
    """
    torch_out, device = is_torch(points), device_of(points)
    pts = as_array(points, "points", ndim=2, min_cols=3)
    size, rng = _grid(voxel_size, point_cloud_range)
    max_points = as_count(max_points_per_voxel, "max_points_per_voxel", 1)
    max_vox = as_count(max_voxels, "max_voxels", 0)
    voxels, coords, num_points = _core.voxelize(pts, size, rng, max_points, max_vox)
    return tuple(like(a, torch_out, device) for a in (voxels, coords, num_points))


def dynamic_voxelize(points: Any, voxel_size: Any, point_cloud_range: Any):
    """Cell ``(z, y, x)`` of every point, same cell rule as :func:`voxelize`.

    Args:
        points: ``(N, F)``, ``F >= 3``.

    Returns:
        ``(N, 3) int32``; rows of ``-1`` for dropped points.
    """
    torch_out, device = is_torch(points), device_of(points)
    pts = as_array(points, "points", ndim=2, min_cols=3)
    size, rng = _grid(voxel_size, point_cloud_range)
    return like(_core.dynamic_voxelize(pts, size, rng), torch_out, device)


def boxes_iou_bev(boxes_a: Any, boxes_b: Any):
    """Exact rotated IoU of the BEV footprints of every pair.

    Args:
        boxes_a: ``(N, >=7)``; boxes_b: ``(M, >=7)``.

    Returns:
        ``(N, M) float32`` in ``[0, 1]``; 0 when both footprints have zero area.
    """
    torch_out, device = is_torch(boxes_a, boxes_b), device_of(boxes_a, boxes_b)
    out = _core.boxes_iou_bev(_boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b"))
    return like(out, torch_out, device)


def boxes_iou_3d(boxes_a: Any, boxes_b: Any):
    """3D IoU of every pair: BEV intersection x height overlap over the union of volumes.

    Args:
        boxes_a: ``(N, >=7)``; boxes_b: ``(M, >=7)``; z is the box centre.

    Returns:
        ``(N, M) float32``.
    """
    torch_out, device = is_torch(boxes_a, boxes_b), device_of(boxes_a, boxes_b)
    out = _core.boxes_iou_3d(_boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b"))
    return like(out, torch_out, device)


def boxes_iou_bev_aligned(boxes_a: Any, boxes_b: Any):
    """Rotated BEV IoU of the pairs ``(boxes_a[i], boxes_b[i])``.

    Args:
        boxes_a, boxes_b: ``(N, >=7)`` each.

    Returns:
        ``(N,) float32``.
    """
    torch_out, device = is_torch(boxes_a, boxes_b), device_of(boxes_a, boxes_b)
    a, b = _boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"boxes_b: expected as many boxes as boxes_a ({a.shape[0]}), got {b.shape[0]}")
    return like(_core.boxes_iou_bev_aligned(a, b), torch_out, device)


def nms_bev(
    boxes: Any,
    scores: Any,
    iou_threshold: float,
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
):
    """Greedy rotated BEV NMS.

    Candidates are visited by descending score (stable: equal scores keep input
    order); a box is suppressed when its rotated BEV IoU with a kept box is
    ``> iou_threshold``.

    Args:
        boxes: ``(N, >=7)``; scores: ``(N,)`` without NaN.
        pre_max_size: keep only this many best-scored candidates first.
        post_max_size: return at most this many boxes.

    Returns:
        ``(K,) int64`` kept indices into ``boxes``, by descending score.
    """
    torch_out, device = is_torch(boxes, scores), device_of(boxes, scores)
    b = _boxes(boxes, "boxes")
    s = _scores(scores, b.shape[0], "boxes")
    thr = as_real(iou_threshold, "iou_threshold")
    pre = as_count(pre_max_size, "pre_max_size", 0, optional=True)
    post = as_count(post_max_size, "post_max_size", 0, optional=True)
    return like(_core.nms_bev(b, s, thr, pre, post), torch_out, device)


def circle_nms(centers: Any, scores: Any, min_distance: float, post_max_size: int | None = None):
    """CenterPoint's circle NMS on BEV centres.

    Candidates are visited by descending score (stable on ties); a centre is
    suppressed when its Euclidean distance to a kept centre is ``<= min_distance``
    metres (computed in float64). CenterPoint's original compares the *squared*
    distance ``<=`` its ``min_radius`` config value, so its configs correspond to
    ``min_distance = sqrt(min_radius)``.

    Args:
        centers: ``(N, 2)`` ``(x, y)``; scores: ``(N,)`` without NaN.
        min_distance: metres, ``>= 0``.
        post_max_size: return at most this many centres.

    Returns:
        ``(K,) int64`` kept indices, by descending score.
    """
    torch_out, device = is_torch(centers, scores), device_of(centers, scores)
    c = as_array(centers, "centers", ndim=2, cols=2)
    s = _scores(scores, c.shape[0], "centers")
    dist = as_real(min_distance, "min_distance")
    if dist < 0:
        raise ValueError(f"min_distance: expected a distance >= 0, got {dist}")
    post = as_count(post_max_size, "post_max_size", 0, optional=True)
    return like(_core.circle_nms(c, s, dist, post), torch_out, device)


def set_num_threads(n: int) -> None:
    """Sets the threads of the Rust kernels' own pool (``1 <= n <= 1024``; independent of torch's).

    ``DGFUSION_NUM_THREADS`` gives the default; values above 1024 count as 1024.
    """
    _core.set_num_threads(as_count(n, "n", 1))


def get_num_threads() -> int:
    """Threads of the Rust kernels (default: ``DGFUSION_NUM_THREADS`` or the CPU count)."""
    return _core.get_num_threads()
