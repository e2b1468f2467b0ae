"""The nuScenes export: LiDAR frame -> global frame, sizes, quaternions, velocities, attributes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from dgfusion.evaluation.nuscenes import (
    default_attribute,
    detections_to_nusc,
    export_results,
    lidar_boxes_to_global,
)
from dgfusion.structures import Detections


def _pose(yaw: float, translation, pitch: float = 0.0) -> np.ndarray:
    q = Quaternion(axis=[0, 0, 1], radians=yaw) * Quaternion(axis=[0, 1, 0], radians=pitch)
    m = np.eye(4)
    m[:3, :3] = q.rotation_matrix
    m[:3, 3] = translation
    return m


def test_identity_transform_hand_computed():
    boxes = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, math.pi / 2, 3.0, 0.0]])
    t, q, v = lidar_boxes_to_global(boxes, np.eye(4), np.eye(4))
    np.testing.assert_allclose(t, [[1.0, 2.0, 0.5]])
    # a quarter turn about z, up to the quaternion's sign
    q0 = q[0] * np.sign(q[0, 0])
    np.testing.assert_allclose(q0, [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], atol=1e-12)
    np.testing.assert_allclose(v, [[3.0, 0.0]], atol=1e-12)
    meta = {"token": "s", "lidar2ego": np.eye(4), "ego2global": np.eye(4)}
    (out,) = detections_to_nusc(Detections(torch.tensor(boxes, dtype=torch.float32), torch.tensor([0.5]), torch.tensor([0])), meta)
    assert out["size"] == [2.0, 4.0, 1.5]  # wlh = (dy, dx, dz)
    assert out["detection_name"] == "car" and out["attribute_name"] == "vehicle.moving"
    assert out["sample_token"] == "s" and out["detection_score"] == 0.5


def test_matches_the_devkit_box_transform_chain():
    """Reference: the devkit's ``Box`` rotated/translated lidar -> ego -> global (as mmdetection3d does)."""
    rng = np.random.default_rng(0)
    lidar2ego = _pose(-1.5, [0.9, 0.0, 1.8], pitch=0.01)
    ego2global = _pose(2.3, [400.0, 1100.0, 0.0], pitch=-0.02)
    boxes = np.column_stack(
        (rng.uniform(-40, 40, (20, 3)), rng.uniform(0.5, 5, (20, 3)), rng.uniform(-math.pi, math.pi, 20), rng.normal(0, 3, (20, 2)))
    )
    t, q, v = lidar_boxes_to_global(boxes, lidar2ego, ego2global)
    for i, b in enumerate(boxes):
        ref = Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], radians=b[6]), velocity=(b[7], b[8], 0.0))
        for pose in (lidar2ego, ego2global):
            ref.rotate(Quaternion(matrix=pose[:3, :3]))
            ref.translate(pose[:3, 3])
        np.testing.assert_allclose(t[i], ref.center, atol=1e-9)
        np.testing.assert_allclose(v[i], ref.velocity[:2], atol=1e-9)
        np.testing.assert_allclose(Quaternion(q[i]).rotation_matrix, ref.orientation.rotation_matrix, atol=1e-9)
        assert abs(math.remainder(quaternion_yaw(Quaternion(q[i])) - quaternion_yaw(ref.orientation), 2 * math.pi)) < 1e-9


def test_default_attribute_rule():
    assert default_attribute("car", 0.0) == "vehicle.parked"
    assert default_attribute("car", 1.0) == "vehicle.moving"
    assert default_attribute("bus", 0.1) == "vehicle.stopped"
    assert default_attribute("bus", 5.0) == "vehicle.moving"
    assert default_attribute("pedestrian", 0.0) == "pedestrian.standing"
    assert default_attribute("pedestrian", 1.0) == "pedestrian.moving"
    assert default_attribute("bicycle", 0.0) == "cycle.without_rider"
    assert default_attribute("motorcycle", 2.0) == "cycle.with_rider"
    assert default_attribute("barrier", 3.0) == ""
    assert default_attribute("traffic_cone", 0.0) == ""
    with pytest.raises(ValueError, match="'tree'"):
        default_attribute("tree", 0.0)


def test_export_keeps_every_sample_drops_unknown_labels_and_caps_boxes():
    metas = [{"token": f"t{i}", "lidar2ego": np.eye(4), "ego2global": _pose(0.3, [10, 0, 0])} for i in range(2)]
    boxes = torch.zeros(6, 9)
    boxes[:, 3:6] = 1.0
    det = Detections(boxes, torch.tensor([0.1, 0.9, 0.5, 0.7, 0.3, 0.2]), torch.tensor([0, 1, -1, 9, 10, 8]))
    res = export_results([det, Detections.empty()], metas, max_boxes=2)
    assert res["meta"]["use_lidar"] and res["meta"]["use_camera"] and not res["meta"]["use_radar"]
    assert set(res["results"]) == {"t0", "t1"} and res["results"]["t1"] == []
    kept = res["results"]["t0"]
    assert [b["detection_score"] for b in kept] == pytest.approx([0.9, 0.7])  # labels -1, 10 dropped; top 2
    assert [b["detection_name"] for b in kept] == ["truck", "traffic_cone"]
    np.testing.assert_allclose(kept[0]["translation"], [10.0, 0.0, 0.0])


def test_export_bad_input_is_named():
    det = Detections.empty()
    with pytest.raises(ValueError, match="'ego2global'"):
        export_results([det], [{"token": "t", "lidar2ego": np.eye(4)}])
    with pytest.raises(ValueError, match="lidar2ego must be a 4x4"):
        export_results([det], [{"token": "t", "lidar2ego": np.eye(3), "ego2global": np.eye(4)}])
    with pytest.raises(ValueError, match="2 detections but 1 metas"):
        export_results([det, det], [{"token": "t"}])
    bad = Detections(torch.zeros(2, 9), torch.zeros(1), torch.zeros(2, dtype=torch.int64))
    with pytest.raises(ValueError, match="sample t: boxes 2, scores 1"):
        detections_to_nusc(bad, {"token": "t", "lidar2ego": np.eye(4), "ego2global": np.eye(4)})


def test_nan_velocity_exports_as_zero():
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0, np.nan, np.nan]])
    _, _, v = lidar_boxes_to_global(boxes, np.eye(4), np.eye(4))
    assert v.tolist() == [[0.0, 0.0]]


def test_split_names_accept_ours_and_the_devkits(tmp_path):
    import json

    from dgfusion.data.nuscenes_splits import split_names

    assert split_names(tmp_path, "val", "v1.0-mini") == ("val", "mini_val")
    assert split_names(tmp_path, "val", "v1.0-trainval") == ("val", "val")
    assert split_names(tmp_path, "mini_val", "v1.0-mini") == ("mini_val", "mini_val")
    (tmp_path / "splits.json").write_text(json.dumps({"train": [], "val": [], "train_split": "mini_train", "val_split": "mini_val"}))
    assert split_names(tmp_path, "mini_val", "v1.0-mini") == ("val", "mini_val")
    assert split_names(tmp_path, "train", "v1.0-mini") == ("train", "mini_train")
