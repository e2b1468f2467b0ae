"""Rotated IoU against shapely (float64) and NMS against plain Python loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from dgfusion.ops import (
    boxes_iou_3d,
    boxes_iou_bev,
    boxes_iou_bev_aligned,
    circle_nms,
    get_num_threads,
    nms_bev,
    set_num_threads,
)


def footprints(boxes) -> np.ndarray:
    """BEV rectangles of ``(N, >=7)`` boxes as shapely polygons, in float64."""
    b = np.asarray(boxes, np.float64).reshape(-1, np.shape(boxes)[-1])
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    u = np.array([-0.5, 0.5, 0.5, -0.5]) * b[:, 3:4]
    v = np.array([-0.5, -0.5, 0.5, 0.5]) * b[:, 4:5]
    corners = np.stack([b[:, 0:1] + u * c - v * s, b[:, 1:2] + u * s + v * c], axis=-1)
    return shapely.polygons(corners)


def shapely_intersections(a, b) -> np.ndarray:
    """``(N, M)`` BEV intersection areas."""
    return shapely.area(shapely.intersection(footprints(a)[:, None], footprints(b)[None, :]))


def reference_iou(a, b) -> np.ndarray:
    """``(N, M)`` BEV IoU from shapely (0 where the union is 0)."""
    inter = shapely_intersections(a, b)
    area_a, area_b = shapely.area(footprints(a)), shapely.area(footprints(b))
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def reference_iou_3d(a, b) -> np.ndarray:
    """``(N, M)`` 3D IoU: shapely BEV intersection x height overlap over the union of volumes."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    top = np.minimum((a64[:, 2] + a64[:, 5] / 2)[:, None], (b64[:, 2] + b64[:, 5] / 2)[None, :])
    bottom = np.maximum((a64[:, 2] - a64[:, 5] / 2)[:, None], (b64[:, 2] - b64[:, 5] / 2)[None, :])
    inter = shapely_intersections(a, b) * np.maximum(top - bottom, 0)
    vol_a, vol_b = a64[:, 3] * a64[:, 4] * a64[:, 5], b64[:, 3] * b64[:, 4] * b64[:, 5]
    union = vol_a[:, None] + vol_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def detection_like(n: int, seed: int, columns: int = 9) -> np.ndarray:
    """Boxes clustered around n / 10 objects (as detector outputs before NMS)."""
    rng = np.random.default_rng(seed)
    objects = np.concatenate(
        [rng.uniform(-50, 50, (max(n // 10, 1), 2)), rng.uniform(-2, 1, (max(n // 10, 1), 1)),
         rng.uniform([0.5, 0.5, 1.0], [12, 3, 4], (max(n // 10, 1), 3)), rng.uniform(-np.pi, np.pi, (max(n // 10, 1), 1))],
        axis=1,
    )
    boxes = objects[rng.integers(0, len(objects), n)]
    jitter = np.concatenate([rng.normal(0, 0.4, (n, 3)), rng.normal(0, 0.1, (n, 3)), rng.normal(0, 0.2, (n, 1))], axis=1)
    boxes = boxes + jitter
    boxes[:, 3:6] = np.abs(boxes[:, 3:6])
    extra = rng.normal(0, 1, (n, columns - 7))
    return np.concatenate([boxes, extra], axis=1).astype(np.float32)


def edge_case_boxes() -> np.ndarray:
    """Touching, nested, identical, crossing, degenerate and far-apart boxes."""
    rows = [
        (0, 0, 0, 2, 1, 1, 0),
        (2, 0, 0, 2, 1, 1, 0),  # touches the first along an edge
        (1, 1, 0, 2, 1, 1, 0),  # touches it at a corner
        (0, 0, 0, 2, 1, 1, 0),  # identical to the first
        (0, 0, 0, 1, 0.5, 1, 0.3),  # nested in the first
        (0, 0, 0, 2, 1, 1, np.pi / 2),  # crossing the first
        (0, 0, 0, 2, 1, 1, np.pi),  # the first, turned by 180 degrees
        (0, 0, 0, 0, 1, 1, 0),  # zero area
        (0, 0, 0, 0, 0, 1, 0.7),  # zero area, a point
        (0.5, 0.25, 0, 1, 0.5, 1, 0),  # nested, sharing two edges with the first
        (1e-7, 0, 0, 2, 1, 1, 1e-7),  # almost identical
        (80, -60, 0, 4, 2, 1, 1.0),  # far away
        (0.3, -0.2, 0, 5, 0.2, 1, np.pi / 4),  # thin diagonal
    ]
    return np.array(rows, np.float32)


def test_iou_bev_matches_shapely_on_edge_cases():
    boxes = edge_case_boxes()
    got = boxes_iou_bev(boxes, boxes)
    assert got.dtype == np.float32 and got.shape == (len(boxes), len(boxes))
    np.testing.assert_allclose(got, reference_iou(boxes, boxes), atol=1e-5, rtol=0)
    # Hand-computed values: touching 0, identical 1, nested area ratio, zero area 0.
    assert got[0, 1] == 0.0 and got[0, 2] == 0.0 and got[0, 11] == 0.0
    assert got[0, 3] == pytest.approx(1.0, abs=1e-6) and got[0, 6] == pytest.approx(1.0, abs=1e-6)
    assert got[0, 4] == pytest.approx(0.25, abs=1e-6) and got[0, 9] == pytest.approx(0.25, abs=1e-6)
    assert got[0, 5] == pytest.approx(1 / 3, abs=1e-6)  # 1x1 overlap, union 3
    assert (got[7] == 0).all() and (got[:, 8] == 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_iou_bev_matches_shapely_on_detection_like_boxes(seed):
    a, b = detection_like(120, seed), detection_like(90, seed + 10)
    b[:30] = a[:30] + np.float32(0.05)  # guarantee overlapping pairs across the two sets
    got = boxes_iou_bev(a, b)
    want = reference_iou(a, b)
    assert (want > 0).sum() > 100  # the clusters overlap
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_iou_3d_matches_shapely_times_height():
    a = np.concatenate([edge_case_boxes(), detection_like(60, 3, columns=7)])
    a[5, 2] = 0.8  # partial height overlap with the first box
    got = boxes_iou_3d(a, a)
    np.testing.assert_allclose(got, reference_iou_3d(a, a), atol=1e-5, rtol=0)
    # Hand-computed: same footprint, heights [-0.5, 0.5] and [0, 1] -> 1/3 of the BEV IoU ratio.
    two = np.array([[0, 0, 0, 2, 2, 1, 0], [0, 0, 0.5, 2, 2, 1, 0]], np.float32)
    assert boxes_iou_3d(two, two)[0, 1] == pytest.approx(1 / 3, abs=1e-6)


def test_aligned_is_the_diagonal():
    a, b = detection_like(200, 4), detection_like(200, 4)
    b[:, :2] += np.float32(0.3)
    np.testing.assert_array_equal(boxes_iou_bev_aligned(a, b), np.diag(boxes_iou_bev(a, b)))
    with pytest.raises(ValueError, match="boxes_b"):
        boxes_iou_bev_aligned(a, b[:10])


def test_torch_float64_non_contiguous_and_empty():
    a = detection_like(30, 5)
    want = boxes_iou_bev(a, a)
    t = torch.from_numpy(a.astype(np.float64))
    got = boxes_iou_bev(t, t)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float32
    np.testing.assert_array_equal(got.numpy(), want)
    wide = np.zeros((30, 18), np.float64)
    wide[:, ::2] = a
    np.testing.assert_array_equal(boxes_iou_bev(wide[:, ::2], a), want)
    np.testing.assert_array_equal(boxes_iou_3d(a.T.copy().T, a), boxes_iou_3d(a, a))  # Fortran order
    assert boxes_iou_bev(np.zeros((0, 7)), a).shape == (0, 30)
    assert boxes_iou_bev(a, np.zeros((0, 9))).shape == (30, 0)
    assert boxes_iou_3d(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0, 0)
    assert boxes_iou_bev_aligned(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).dtype == np.int64
    assert circle_nms(np.zeros((0, 2)), np.zeros(0), 1.0).shape == (0,)
    keep = nms_bev(t, torch.ones(30), 0.5)
    assert isinstance(keep, torch.Tensor) and keep.dtype == torch.int64


def test_thread_count_does_not_change_results():
    a, b = detection_like(300, 6), detection_like(250, 7)
    scores = np.random.default_rng(0).uniform(size=300).astype(np.float32)
    before = get_num_threads()
    try:
        runs = []
        for n in (1, 2, 3):
            set_num_threads(n)
            runs.append((boxes_iou_bev(a, b), boxes_iou_3d(a, b), boxes_iou_bev_aligned(a, a[::-1]), nms_bev(a, scores, 0.2)))
    finally:
        set_num_threads(before)
    for run in runs[1:]:
        for got, want in zip(run, runs[0]):
            np.testing.assert_array_equal(got, want)


# --- NMS -------------------------------------------------------------------------------


def reference_nms(ious, scores, threshold, pre_max_size=None, post_max_size=None):
    """Greedy NMS written plainly, on a (shapely) IoU matrix."""
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))  # sorted() is stable
    if pre_max_size is not None:
        order = order[:pre_max_size]
    keep: list[int] = []
    for i in order:
        if post_max_size is not None and len(keep) >= post_max_size:
            break
        if all(ious[k, i] <= threshold for k in keep):
            keep.append(i)
    return np.array(keep, np.int64)


@pytest.mark.parametrize("threshold,pre,post", [(0.1, None, None), (0.5, None, None), (0.25, 150, 40), (0.05, None, 83)])
def test_nms_bev_matches_python_loop(threshold, pre, post):
    boxes = detection_like(400, 8)
    rng = np.random.default_rng(9)
    scores = np.round(rng.uniform(size=400), 2).astype(np.float32)  # many ties
    ious = reference_iou(boxes, boxes)
    near = (np.abs(ious - threshold) < 1e-6) & (ious != threshold)
    assert not near.any(), "a pair sits on the threshold; pick another seed"
    got = nms_bev(boxes, scores, threshold, pre_max_size=pre, post_max_size=post)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, reference_nms(ious, scores, threshold, pre, post))


def test_nms_hand_built_and_stable_ties():
    boxes = np.array([[0, 0, 0, 4, 2, 1, 0], [0.5, 0, 0, 4, 2, 1, 0], [10, 0, 0, 4, 2, 1, 0]], np.float32)
    # Equal scores: input order decides, so box 0 suppresses box 1 (IoU 7/9).
    np.testing.assert_array_equal(nms_bev(boxes, np.ones(3), 0.5), [0, 2])
    np.testing.assert_array_equal(nms_bev(boxes, [0.1, 0.9, 0.5], 0.5), [1, 2])
    np.testing.assert_array_equal(nms_bev(boxes, [0.1, 0.9, 0.5], 0.8), [1, 2, 0])  # 7/9 <= 0.8
    np.testing.assert_array_equal(nms_bev(boxes, [0.1, 0.9, 0.5], 0.5, pre_max_size=1), [1])
    np.testing.assert_array_equal(nms_bev(boxes, [0.1, 0.9, 0.5], 0.5, post_max_size=0), np.zeros(0))


def reference_circle_nms(centers, scores, min_distance, post_max_size=None):
    """CenterPoint's loop, with the squared distance compared to min_distance ** 2."""
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    suppressed = np.zeros(len(scores), bool)
    keep = []
    for p, i in enumerate(order):
        if suppressed[i]:
            continue
        keep.append(i)
        for j in order[p + 1:]:
            dist2 = (float(centers[i, 0]) - float(centers[j, 0])) ** 2 + (float(centers[i, 1]) - float(centers[j, 1])) ** 2
            if dist2 <= min_distance**2:
                suppressed[j] = True
    return np.array(keep[:post_max_size], np.int64)


@pytest.mark.parametrize("min_distance,post", [(0.5, None), (2.0, None), (4.0, 30)])
def test_circle_nms_matches_python_loop(min_distance, post):
    boxes = detection_like(500, 11)
    scores = np.round(np.random.default_rng(12).uniform(size=500), 2).astype(np.float32)
    got = circle_nms(boxes[:, :2], scores, min_distance, post_max_size=post)
    np.testing.assert_array_equal(got, reference_circle_nms(boxes[:, :2], scores, min_distance, post))
    # A kept set is pairwise farther apart than min_distance.
    kept = boxes[got, :2].astype(np.float64)
    d = np.sqrt(((kept[:, None] - kept[None]) ** 2).sum(-1)) + np.eye(len(kept)) * 1e9
    assert d.min() > min_distance


def test_circle_nms_hand_built():
    centers = np.array([[0, 0], [1, 0], [3, 0], [0, 2]], np.float32)
    scores = np.array([0.5, 0.9, 0.8, 0.1], np.float32)
    np.testing.assert_array_equal(circle_nms(centers, scores, 1.5), [1, 2, 3])
    np.testing.assert_array_equal(circle_nms(centers, scores, 2.0), [1, 3])  # distance 2 exactly: suppressed


# --- bad input -------------------------------------------------------------------------

B7 = np.zeros((3, 7), np.float32)


@pytest.mark.parametrize(
    "call,error,name",
    [
        (lambda: boxes_iou_bev(np.zeros((3, 6)), B7), ValueError, "boxes_a"),
        (lambda: boxes_iou_bev(B7, np.zeros(7)), ValueError, "boxes_b"),
        (lambda: boxes_iou_3d(B7, np.zeros((2, 3, 7))), ValueError, "boxes_b"),
        (lambda: boxes_iou_bev(np.array([["x"] * 7]), B7), TypeError, "boxes_a"),
        (lambda: boxes_iou_bev_aligned(object(), B7), TypeError, "boxes_a"),
        (lambda: nms_bev(B7, np.zeros(2), 0.5), ValueError, "scores"),
        (lambda: nms_bev(B7, np.zeros((3, 1)), 0.5), ValueError, "scores"),
        (lambda: nms_bev(B7, [0.1, np.nan, 0.2], 0.5), ValueError, "scores"),
        (lambda: nms_bev(np.zeros((3, 5)), np.zeros(3), 0.5), ValueError, "boxes"),
        (lambda: nms_bev(B7, np.zeros(3), float("nan")), ValueError, "iou_threshold"),
        (lambda: nms_bev(B7, np.zeros(3), "0.5"), TypeError, "iou_threshold"),
        (lambda: nms_bev(B7, np.zeros(3), 0.5, pre_max_size=-1), ValueError, "pre_max_size"),
        (lambda: nms_bev(B7, np.zeros(3), 0.5, post_max_size=2.0), TypeError, "post_max_size"),
        (lambda: nms_bev(B7, np.zeros(3), 0.5, pre_max_size=2**64), ValueError, "pre_max_size"),
        (lambda: boxes_iou_bev(torch.zeros((3, 7), device="meta"), B7), TypeError, "boxes_a"),
        (lambda: circle_nms(np.zeros((3, 3)), np.zeros(3), 1.0), ValueError, "centers"),
        (lambda: circle_nms(np.zeros((3, 2)), np.zeros(4), 1.0), ValueError, "scores"),
        (lambda: circle_nms(np.zeros((3, 2)), np.zeros(3), -1.0), ValueError, "min_distance"),
        (lambda: circle_nms(np.zeros((3, 2)), np.zeros(3), float("nan")), ValueError, "min_distance"),
    ],
)
def test_bad_input_names_the_argument(call, error, name):
    with pytest.raises(error, match=name):
        call()


def test_unallocatable_matrix_is_an_error_not_an_abort():
    try:
        heuristic = open("/proc/sys/vm/overcommit_memory").read().strip() == "0"
    except OSError:
        heuristic = False
    if not heuristic:
        pytest.skip("needs Linux heuristic overcommit to refuse huge buffers")
    boxes = np.zeros((200_000, 7), np.float32)  # a 160 GB matrix: the size asked for is named
    with pytest.raises(MemoryError, match=f"boxes_b: cannot allocate {200_000**2 * 4} bytes"):
        boxes_iou_bev(boxes, boxes)


def test_non_finite_boxes_do_not_crash():
    boxes = detection_like(20, 13)
    boxes[3, 0] = np.nan
    boxes[5, 6] = np.inf
    boxes[7, 3] = -np.inf
    ious = boxes_iou_bev(boxes, boxes)
    assert np.isfinite(ious).all() and ((ious >= 0) & (ious <= 1)).all()
    assert (ious[3] == 0).all()
    nms_bev(boxes, np.arange(20, dtype=np.float32), 0.5)
