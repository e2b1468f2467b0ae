"""Breakdown subsets on a hand-built nuScenes database, evaluated by the devkit.

The database has two samples with seven annotations whose distance, volume,
visibility and hardness are chosen by hand, so each subset's box counts and the
AP values below follow from the table by hand.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from dgfusion.evaluation.breakdown import (  # noqa: E402
    Subset,
    default_subsets,
    evaluate_breakdown,
    box_volume,
    has_hardness,
    subset_predicate,
    to_markdown,
)

VERSION = "v1.0-tiny"
EGO = {"s0": (100.0, 200.0, 0.0), "s1": (110.0, 200.0, 0.0)}
IDENTITY = [1.0, 0.0, 0.0, 0.0]
YAW90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]

# (sample, category, offset from ego (x, y), size (w, l, h), visibility, hardness)
# distance / volume in comments.
ANNOTATIONS = [
    ("s0", "vehicle.car", (10.0, 0.0), (2.0, 4.5, 1.6), "4", "easy"),  # 10 m, 14.4
    ("s0", "human.pedestrian.adult", (0.0, 25.0), (0.6, 0.6, 1.7), "2", "lidar_hard"),  # 25 m, 0.612
    ("s0", "vehicle.truck", (-45.0, 0.0), (2.5, 8.0, 3.0), "4", "camera_hard"),  # 45 m, 60
    ("s0", "movable_object.barrier", (5.0, 5.0), (2.0, 0.5, 1.0), "1", "camera_hard"),  # 7.07 m, 1.0
    ("s0", "animal", (3.0, 3.0), (0.5, 1.0, 0.5), "4", "easy"),  # not a detection class
    ("s1", "vehicle.car", (30.0, 3.0), (2.0, 4.5, 1.6), "3", "easy"),  # 30.15 m, 14.4
    ("s1", "vehicle.bus.rigid", (0.0, -15.0), (3.0, 11.0, 3.5), "4", "easy"),  # 15 m, 115.5
    ("s1", "vehicle.bicycle", (12.0, -12.0), (0.6, 1.8, 1.2), "4", "lidar_hard"),  # 16.97 m, 1.296
]
DETECTION_NAME = {
    "vehicle.car": "car",
    "human.pedestrian.adult": "pedestrian",
    "vehicle.truck": "truck",
    "movable_object.barrier": "barrier",
    "vehicle.bus.rigid": "bus",
    "vehicle.bicycle": "bicycle",
}


def _write_database(root: Path) -> None:
    tables: dict[str, list] = {name: [] for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
        "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    categories = sorted({a[1] for a in ANNOTATIONS})
    tables["category"] = [{"token": f"cat-{c}", "name": c, "description": ""} for c in categories]
    tables["visibility"] = [{"token": v, "level": lvl, "description": ""}
                            for v, lvl in (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))]
    tables["sensor"] = [{"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    tables["calibrated_sensor"] = [{"token": "cs", "sensor_token": "lidar", "translation": [0, 0, 1.8],
                                    "rotation": IDENTITY, "camera_intrinsic": []}]
    tables["log"] = [{"token": "log", "logfile": "", "vehicle": "", "date_captured": "", "location": "x"}]
    tables["map"] = [{"token": "map", "log_tokens": ["log"], "category": "semantic_prior", "filename": "map.png"}]
    (root / "map.png").write_bytes(b"")
    tables["scene"] = [{"token": "scene", "log_token": "log", "nbr_samples": 2, "first_sample_token": "s0",
                        "last_sample_token": "s1", "name": "scene-tiny", "description": ""}]
    for i, (token, ego) in enumerate(EGO.items()):
        stamp = 1_000_000 + 500_000 * i
        tables["sample"].append({"token": token, "timestamp": stamp, "scene_token": "scene",
                                 "prev": "s0" if i else "", "next": "" if i else "s1"})
        tables["ego_pose"].append({"token": f"ego-{token}", "timestamp": stamp, "translation": list(ego),
                                   "rotation": IDENTITY})
        tables["sample_data"].append({"token": f"sd-{token}", "sample_token": token, "ego_pose_token": f"ego-{token}",
                                      "calibrated_sensor_token": "cs", "timestamp": stamp, "fileformat": "pcd",
                                      "is_key_frame": True, "height": 0, "width": 0, "filename": "",
                                      "prev": "", "next": ""})
    for k, (sample, category, (dx, dy), size, vis, hardness) in enumerate(ANNOTATIONS):
        ego = EGO[sample]
        tables["instance"].append({"token": f"inst-{k}", "category_token": f"cat-{category}", "nbr_annotations": 1,
                                   "first_annotation_token": f"ann-{k}", "last_annotation_token": f"ann-{k}"})
        tables["sample_annotation"].append({
            "token": f"ann-{k}", "sample_token": sample, "instance_token": f"inst-{k}",
            "visibility_token": vis, "attribute_tokens": [], "translation": [ego[0] + dx, ego[1] + dy, 1.0],
            "size": list(size), "rotation": YAW90 if k % 2 else IDENTITY, "prev": "", "next": "",
            "num_lidar_pts": 5, "num_radar_pts": 0, "dgfusion_hardness": hardness,
        })
    version_dir = root / VERSION
    version_dir.mkdir(parents=True)
    for name, rows in tables.items():
        (version_dir / f"{name}.json").write_text(json.dumps(rows))
    (version_dir / "splits.json").write_text(json.dumps({"tiny_val": ["scene-tiny"]}))


def _gt_as_predictions(nusc, path: Path) -> Path:
    results = {token: [] for token in EGO}
    for ann in nusc.sample_annotation:
        name = DETECTION_NAME.get(ann["category_name"])
        if name is not None:
            results[ann["sample_token"]].append({
                "sample_token": ann["sample_token"], "translation": ann["translation"], "size": ann["size"],
                "rotation": ann["rotation"], "velocity": [0.0, 0.0], "detection_name": name,
                "detection_score": 0.9, "attribute_name": "",
            })
    meta = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": results}))
    return path


@pytest.fixture(scope="module")
def nusc_and_results(tmp_path_factory):
    from nuscenes import NuScenes

    root = tmp_path_factory.mktemp("tiny_nusc")
    _write_database(root)
    nusc = NuScenes(VERSION, dataroot=str(root), verbose=False)
    return nusc, _gt_as_predictions(nusc, root / "results.json"), root


def _rows(result) -> dict:
    return {row["name"]: row for row in result["subsets"]}


def test_counts_follow_the_masks(nusc_and_results):
    nusc, results, root = nusc_and_results
    assert has_hardness(nusc)
    result = evaluate_breakdown(nusc, results, "tiny_val", root / "out_pred")
    rows = _rows(result)
    # (num_gt, num_pred): predictions masked for distance/volume, GT for visibility/hardness.
    expected = {
        "all": (7, 7),
        "distance 0-20 m": (7, 4),  # car 10, barrier 7.1, bus 15, bicycle 17.0
        "distance 20-40 m": (7, 2),  # pedestrian 25, car 30.1
        "distance 40+ m": (7, 1),  # truck 45
        "visibility 4": (4, 7),  # car s0, truck, bus, bicycle
        "visibility 1/2/3": (3, 7),  # pedestrian, barrier, car s1
        "volume 0-10 m^3": (7, 3),  # pedestrian, barrier, bicycle
        "volume 10-30 m^3": (7, 2),  # two cars
        "volume 30+ m^3": (7, 2),  # truck, bus
        "hardness lidar_hard": (2, 7),
        "hardness camera_hard": (2, 7),
        "hardness easy": (3, 7),
    }
    assert {name: (row["num_gt"], row["num_pred"]) for name, row in rows.items()} == expected
    assert (root / "out_pred" / "breakdown.json").is_file()
    assert json.loads((root / "out_pred" / "breakdown.json").read_text())["subsets"][0]["name"] == "all"


def test_gt_as_predictions_gives_ap_one_in_each_subset(nusc_and_results):
    nusc, results, root = nusc_and_results
    result = evaluate_breakdown(nusc, results, "tiny_val", root / "out_both", geometric_mask="both")
    for row in result["subsets"]:
        if row["axis"] in ("all", "distance", "volume"):
            assert row["num_gt"] == row["num_pred"] > 0, row["name"]
            assert row["classes_present"], row["name"]
            for name in row["classes_present"]:
                assert row["per_class_ap"][name] == pytest.approx(1.0), (row["name"], name)
            assert row["mAP_present"] == pytest.approx(1.0)
            # The devkit's mAP averages all 10 classes: absent ones count 0.
            assert row["mAP"] == pytest.approx(len(row["classes_present"]) / 10)
            assert row["recall"]["recall"]["0.7"] == pytest.approx(1.0)
    rows = _rows(result)
    assert rows["distance 0-20 m"]["classes_present"] == ["barrier", "bicycle", "bus", "car"]


def test_partial_masks_score_misses_and_false_positives(nusc_and_results):
    nusc, results, root = nusc_and_results
    rows = _rows(evaluate_breakdown(nusc, results, "tiny_val", root / "out_pred2"))
    # Predictions masked to 0-20 m keep 1 of the 2 cars: recall 0.5 at precision 1.
    # The devkit samples precision at recall 0, 0.01, ..., 1 and averages indices 11..100
    # (90 values): indices 11..50 have precision 1, so AP = 40 * (1 - 0.1) / 90 / 0.9 = 4/9.
    near = rows["distance 0-20 m"]
    assert near["per_class_ap"]["car"] == pytest.approx(4 / 9)
    assert near["per_class_ap"]["bus"] == pytest.approx(1.0)
    assert near["per_class_ap"]["pedestrian"] == 0.0  # its only GT is at 25 m, never predicted here
    # GT masked to visibility 4 keeps car s0 only, but both car predictions stay: the s1 car is a FP.
    vis4 = rows["visibility 4"]
    assert vis4["per_class_ap"]["truck"] == pytest.approx(1.0)
    assert vis4["per_class_ap"]["car"] < 1.0
    assert "pedestrian" not in vis4["classes_present"]
    # Recall (class-agnostic, IoU > t) of a GT-masked subset: every kept GT is predicted exactly.
    assert rows["hardness lidar_hard"]["recall"]["recall"]["0.5"] == pytest.approx(1.0)
    # ... and of a prediction-masked subset: 1 of the 7 GT boxes is beyond 40 m.
    assert rows["distance 40+ m"]["recall"]["recalled"]["0.5"] == 1


def test_markdown_states_the_masks(nusc_and_results):
    nusc, results, root = nusc_and_results
    result = evaluate_breakdown(
        nusc, results, "tiny_val", root / "out_md",
        subsets=[Subset("all", "all", "none"), Subset("visibility 4", "visibility", "gt", values=("4",))],
    )
    text = to_markdown(result)
    assert "| visibility 4 | GT | 4 | 7 |" in text
    assert "false positives" in text
    assert (root / "out_md" / "breakdown.md").read_text() == text


def test_bad_subsets_are_rejected():
    with pytest.raises(ValueError, match="mask must be 'gt'"):
        Subset("v", "visibility", "pred", values=("4",))
    with pytest.raises(ValueError, match="geometric_mask"):
        default_subsets("gt")
    assert [s.name for s in default_subsets(hardness=True)][-1] == "hardness easy"


def _devkit_box(ego_x: float = 1.0, size=(1.0, 1.0, 1.0)):
    from nuscenes.eval.detection.data_classes import DetectionBox

    return DetectionBox(sample_token="s0", translation=(ego_x, 0.0, 0.0), size=size, rotation=IDENTITY, ego_translation=(ego_x, 0.0, 0.0))


@pytest.mark.parametrize("mask", ["pred", "both"])
def test_a_box_exactly_at_a_range_boundary_is_in_the_upper_subset(mask):
    """``low <= value < high``: 20 m is in 20-40 m, 40 m in 40+, 10 m^3 in 10-30, 30 m^3 in 30+; a hair
    below each is in the subset under it. Every box is in exactly one row of its axis."""
    rows = [s for s in default_subsets(mask) if s.axis in ("distance", "volume")]
    below = lambda v: float(np.nextafter(v, 0.0))  # noqa: E731
    cases = [
        ("distance", _devkit_box(0.0), "distance 0-20 m"),
        ("distance", _devkit_box(below(20.0)), "distance 0-20 m"),
        ("distance", _devkit_box(20.0), "distance 20-40 m"),
        ("distance", _devkit_box(below(40.0)), "distance 20-40 m"),
        ("distance", _devkit_box(40.0), "distance 40+ m"),
        ("volume", _devkit_box(size=(2.0, 5.0, below(1.0))), "volume 0-10 m^3"),
        ("volume", _devkit_box(size=(2.0, 5.0, 1.0)), "volume 10-30 m^3"),
        ("volume", _devkit_box(size=(2.0, 5.0, below(3.0))), "volume 10-30 m^3"),
        ("volume", _devkit_box(size=(2.0, 5.0, 3.0)), "volume 30+ m^3"),
    ]
    for axis, box, want in cases:
        value = box.ego_dist if axis == "distance" else box_volume(box)
        assert [s.name for s in rows if s.axis == axis and subset_predicate(s)(box)] == [want], (axis, value)
    assert [_devkit_box(below(20.0)).ego_dist, box_volume(_devkit_box(size=(2.0, 5.0, below(1.0))))] < [20.0, 10.0]
