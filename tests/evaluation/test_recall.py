"""Recall at 3D IoU thresholds against hand-computed overlaps (OpenPCDet's rule)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dgfusion.evaluation.recall import detection_boxes_to_array, recall_at_iou, sample_recall_counts

# Sample 0, GT boxes (x, y, z, dx, dy, dz, yaw) and the IoU of their best prediction:
GT0 = np.array([
    [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],  # pred shifted 1 m in x: 4 / (8 + 8 - 4) = 1/3
    [10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],  # pred shifted 0.5 m in y: 6 / (16 - 6) = 0.6
    [20.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2],  # same footprint as a (2, 4) box at yaw 0: 1
    [30.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],  # best pred 1.5 m up in z: 2 / (16 - 2) = 1/7
    [40.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],  # nothing near: 0
])
PRED0 = np.array([
    [1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],
    [10.0, 0.5, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],
    [20.0, 0.0, 0.0, 2.0, 4.0, 2.0, 0.0, 0.0, 0.0],
    [30.0, 0.0, 1.5, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],
])
# Sample 1: one prediction covers two GT boxes: 4 / 12 = 1/3 for each (no one-to-one).
GT1 = np.array([[0.0, -1.0, 0.0, 2.0, 2.0, 2.0, 0.0], [0.0, 1.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
PRED1 = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])


def test_single_sample_counts():
    # IoUs 1/3, 0.6, 1, 1/7, 0 -> > 0.3: 3, > 0.5: 2, > 0.7: 1
    assert sample_recall_counts(PRED0, GT0).tolist() == [3, 2, 1]


def test_dataset_recall_sums_over_samples_and_ignores_class():
    # Sample 2 has GT but no predictions, sample 3 predictions but no GT.
    result = recall_at_iou([PRED0, PRED1, np.zeros((0, 9)), PRED1], [GT0, GT1, GT1[:1], np.zeros((0, 7))])
    assert result.num_gt == 8
    assert result.recalled == (5, 2, 1)
    assert result.recall == pytest.approx({0.3: 5 / 8, 0.5: 2 / 8, 0.7: 1 / 8})
    assert result.to_dict()["recalled"] == {"0.3": 5, "0.5": 2, "0.7": 1}


def test_global_frame_offset_keeps_precision():
    offset = np.array([1234.5, -987.25, 3.0, 0, 0, 0, 0])
    far = recall_at_iou([PRED0[:, :7] + offset], [GT0 + offset])
    assert far.recalled == (3, 2, 1)


def test_score_threshold_drops_low_scores():
    scores = np.array([0.9, 0.1, 0.9, 0.9])
    result = recall_at_iou([PRED0], [GT0], pred_scores=[scores], score_threshold=0.5)
    assert result.recalled == (2, 1, 1)  # the 0.6 box is gone


def test_torch_input_and_empty_gt():
    torch = pytest.importorskip("torch")
    result = recall_at_iou([torch.from_numpy(PRED0)], [torch.from_numpy(GT0)])
    assert result.recalled == (3, 2, 1)
    empty = recall_at_iou([PRED0], [np.zeros((0, 7))])
    assert empty.num_gt == 0 and math.isnan(empty.recall[0.5])


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="gt_boxes"):
        recall_at_iou([PRED0], [np.zeros((3, 5))])
    with pytest.raises(ValueError, match="samples"):
        recall_at_iou([PRED0, PRED0], [GT0])
    with pytest.raises(ValueError, match="thresholds"):
        recall_at_iou([PRED0], [GT0], thresholds=(1.5,))
    with pytest.raises(ValueError, match="pred_scores"):
        recall_at_iou([PRED0], [GT0], score_threshold=0.1)


def test_devkit_boxes_convert_to_our_layout():
    pytest.importorskip("nuscenes")
    from nuscenes.eval.detection.data_classes import DetectionBox
    from pyquaternion import Quaternion

    yaw = 2.5
    box = DetectionBox(translation=(1.0, 2.0, 3.0), size=(2.0, 4.5, 1.6),
                       rotation=tuple(Quaternion(axis=(0, 0, 1), angle=yaw).elements))
    np.testing.assert_allclose(detection_boxes_to_array([box])[0], [1.0, 2.0, 3.0, 4.5, 2.0, 1.6, yaw], atol=1e-9)


def test_an_iou_exactly_at_the_threshold_is_not_recalled():
    """OpenPCDet's strict ``>``: a prediction of half the GT box's length inside it has IoU 1/2
    exactly, which is no recall at 0.5 but is at the next float32 below 0.5 (IoUs are float32
    and, as in OpenPCDet, compared with the threshold in float32)."""
    from dgfusion.ops import boxes_iou_3d

    gt = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    pred = np.array([[0.5, 0.0, 0.0, 1.0, 2.0, 2.0, 0.0]])  # x in [0, 1] of [-1, 1]: 4 / 8
    assert float(np.asarray(boxes_iou_3d(pred.astype(np.float32), gt.astype(np.float32)))[0, 0]) == 0.5
    just_below = float(np.nextafter(np.float32(0.5), np.float32(0.0)))
    assert sample_recall_counts(pred, gt, (0.5, just_below)).tolist() == [0, 1]
    assert recall_at_iou([pred], [gt], thresholds=(0.3, 0.5, 0.7)).recalled == (1, 0, 0)
