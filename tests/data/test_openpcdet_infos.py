"""OpenPCDet nuScenes info files (a plain list of dicts) read into our records.

The file is written here the way OpenPCDet's ``fill_trainval_infos`` writes it, from a
synthetic set: keyframe poses and sweeps from the devkit tables as OpenPCDet computes
them (``transform_matrix`` chains, ``max_sweeps - 1`` entries with its padding), boxes,
names, counts and cameras converted from our own records.
"""

from __future__ import annotations

import math
import pickle
from functools import reduce

import numpy as np
import pytest

from dgfusion.data import create_infos, read_openpcdet_infos
from dgfusion.data.infos import load_infos
from dgfusion.data.records import RECORD_KEYS

VERSION = "v1.0-mini"
MAX_SWEEPS = 11  # OpenPCDet's max_sweeps: 10 entries, a scene's first keyframe (9 earlier scans) padded


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    from dgfusion.data.synthetic import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("syn_openpcdet"), scenes=2, samples_per_scene=2, seed=3, objects_per_scene=20)
    return root, NuScenes(VERSION, str(root), verbose=False), create_infos(root, VERSION, "all")


def _transform(record: dict, inverse: bool) -> np.ndarray:
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    return transform_matrix(record["translation"], Quaternion(record["rotation"]), inverse=inverse)


def to_openpcdet(nusc, ours: dict, max_sweeps: int = MAX_SWEEPS) -> dict:
    """One OpenPCDet info (``fill_trainval_infos`` with ``with_cam=True``) for our record."""
    ref_sd = nusc.get("sample_data", ours["lidar_token"])
    ref_from_car = _transform(nusc.get("calibrated_sensor", ref_sd["calibrated_sensor_token"]), inverse=True)
    car_from_global = _transform(nusc.get("ego_pose", ref_sd["ego_pose_token"]), inverse=True)
    ref_time = 1e-6 * ref_sd["timestamp"]
    front = ours["cams"]["CAM_FRONT"]
    info = {
        "lidar_path": ref_sd["filename"],
        "cam_front_path": front["path"],
        "cam_intrinsic": front["intrinsics"],
        "token": ours["token"],
        "sweeps": [],
        "ref_from_car": ref_from_car,
        "car_from_global": car_from_global,
        "timestamp": ref_time,
        "cams": {},
    }
    for name, cam in ours["cams"].items():
        sd = nusc.get("sample_data", cam["sample_data_token"])
        cs, pose = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
        info["cams"][name] = {
            "data_path": cam["path"],
            "type": name,
            "sample_data_token": sd["token"],
            "sensor2ego_translation": cs["translation"],
            "sensor2ego_rotation": cs["rotation"],
            "ego2global_translation": pose["translation"],
            "ego2global_rotation": pose["rotation"],
            "timestamp": sd["timestamp"],
            "sensor2lidar_rotation": cam["camera2lidar"][:3, :3],
            "sensor2lidar_translation": cam["camera2lidar"][:3, 3],
            "camera_intrinsics": cam["intrinsics"],
        }
    sweeps, sd = [], ref_sd
    while len(sweeps) < max_sweeps - 1:
        if sd["prev"] == "":
            if not sweeps:
                sweeps.append({"lidar_path": ref_sd["filename"], "sample_data_token": sd["token"], "transform_matrix": None, "time_lag": 0})
            else:
                sweeps.append(sweeps[-1])
        else:
            sd = nusc.get("sample_data", sd["prev"])
            global_from_car = _transform(nusc.get("ego_pose", sd["ego_pose_token"]), inverse=False)
            car_from_current = _transform(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), inverse=False)
            sweeps.append(
                {
                    "lidar_path": sd["filename"],
                    "sample_data_token": sd["token"],
                    "transform_matrix": reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current]),
                    "global_from_car": global_from_car,
                    "car_from_current": car_from_current,
                    "time_lag": ref_time - 1e-6 * sd["timestamp"],
                }
            )
    info["sweeps"] = sweeps
    keep = ours["num_lidar_pts"] + ours["num_radar_pts"] > 0  # OpenPCDet drops boxes without points
    boxes = ours["gt_boxes"].astype(np.float64)
    boxes[~ours["velocity_valid"], 7:9] = np.nan
    velocity = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], axis=1)
    names = np.array([n if label >= 0 else "ignore" for n, label in zip(ours["gt_names"], ours["gt_labels"])])
    info["gt_boxes"] = boxes[keep]
    info["gt_boxes_velocity"] = velocity[keep]
    info["gt_names"] = names[keep]
    info["gt_boxes_token"] = np.array(ours["ann_tokens"])[keep]
    info["num_lidar_pts"] = ours["num_lidar_pts"][keep]
    info["num_radar_pts"] = ours["num_radar_pts"][keep]
    return info


def expected_record(ours: dict, max_sweeps: int = MAX_SWEEPS) -> dict:
    """Ours as the OpenPCDet file can give it back: its boxes only, the format's defaults."""
    keep = ours["num_lidar_pts"] + ours["num_radar_pts"] > 0
    out = dict(ours, scene_name="", lidar_token="", sweeps=ours["sweeps"][: max_sweeps - 1])
    for key in ("gt_boxes", "velocity_valid", "gt_labels", "num_lidar_pts", "num_radar_pts", "valid_flag"):
        out[key] = ours[key][keep]
    for key in ("gt_names", "ann_tokens"):
        out[key] = [v for v, k in zip(ours[key], keep) if k]
    m = int(keep.sum())
    out.update(visibility=np.zeros(m, dtype=np.int64), attributes=[""] * m, instance_tokens=[""] * m, hardness=["unknown"] * m)
    return out


def assert_same_record(got: dict, want: dict) -> None:
    assert set(got) == set(RECORD_KEYS) == set(want)
    for key in RECORD_KEYS:
        a, b = got[key], want[key]
        assert type(a) is type(b), key
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, key
            if key == "gt_boxes":
                np.testing.assert_allclose(a, b, atol=1e-5, err_msg=key)
            elif b.dtype.kind == "f":
                np.testing.assert_allclose(a, b, atol=1e-9, err_msg=key)
            else:
                np.testing.assert_array_equal(a, b, err_msg=key)
        elif key == "sweeps":
            assert len(a) == len(b)
            for s, t in zip(a, b):
                assert s["path"] == t["path"]
                assert s["sensor2lidar"].dtype == np.float64 and s["sensor2lidar"].shape == (4, 4)
                np.testing.assert_allclose(s["sensor2lidar"], t["sensor2lidar"], atol=1e-6)
                assert s["time_lag"] == pytest.approx(t["time_lag"], abs=1e-9)
        elif key == "cams":
            assert list(a) == list(b)
            for name in b:
                assert set(a[name]) == set(b[name])
                assert a[name]["path"] == b[name]["path"] and a[name]["sample_data_token"] == b[name]["sample_data_token"]
                assert a[name]["timestamp"] == b[name]["timestamp"]
                for m in ("intrinsics", "camera2lidar", "lidar2image"):
                    assert a[name][m].dtype == np.float64
                    np.testing.assert_allclose(a[name][m], b[name][m], atol=1e-9, err_msg=f"{name} {m}")
        elif key == "timestamp":
            assert a == pytest.approx(b, abs=1e-6)
        else:
            assert a == b, key


def _write(tmp_path, infos, name="nuscenes_infos_10sweeps_train.pkl"):
    path = tmp_path / name
    path.write_bytes(pickle.dumps(infos))
    return path


@pytest.fixture(scope="module")
def openpcdet(synthetic):
    _, nusc, ours = synthetic
    return [to_openpcdet(nusc, r) for r in ours]


def test_records_equal_ours(synthetic, openpcdet, tmp_path):
    _, _, ours = synthetic
    read = read_openpcdet_infos(_write(tmp_path, openpcdet))
    assert len(read) == len(ours) == 4
    assert [len(i["sweeps"]) for i in openpcdet] == [MAX_SWEEPS - 1] * 4
    assert openpcdet[0]["sweeps"][-1] is openpcdet[0]["sweeps"][-2]  # the padding repeats the oldest sweep
    assert [len(r["sweeps"]) for r in read] == [9, 10, 9, 10]
    for got, want, raw in zip(read, ours, openpcdet):
        assert_same_record(got, expected_record(want))
        assert 0 < len(got["gt_boxes"]) < len(want["gt_boxes"])  # the file lacks the boxes without points
        assert got["lidar_path"].startswith("samples/LIDAR_TOP/")
        assert [s["path"] for s in got["sweeps"]] == [s["lidar_path"] for s in raw["sweeps"][: len(want["sweeps"])]]
    # load_infos (behind --infos) recognises the plain list.
    for got, want in zip(load_infos(_write(tmp_path, openpcdet, "again.pkl")), read):
        assert_same_record(got, want)


def test_read_boxes_reproduce_num_lidar_pts(synthetic, openpcdet, tmp_path):
    root, _, _ = synthetic
    for record in read_openpcdet_infos(_write(tmp_path, openpcdet)):
        points = np.fromfile(root / record["lidar_path"], dtype=np.float32).reshape(-1, 5)
        counts = np.array([_points_in_box(points, b) for b in record["gt_boxes"].astype(np.float64)])
        assert np.all(record["num_lidar_pts"] > 0)
        assert np.mean(np.abs(counts - record["num_lidar_pts"]) <= 1) >= 0.95


def _points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """Independent numpy count: rotate into the box frame, compare with half sizes (faces inclusive)."""
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = math.cos(box[6]), math.sin(box[6])
    lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return int(((np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)).sum())


def test_ignore_names_nan_velocity_padding_and_test_split(openpcdet, tmp_path):
    infos = pickle.loads(pickle.dumps(openpcdet[:2]))
    first = infos[0]
    first["gt_names"][1] = "ignore"  # OpenPCDet's name of every category outside the 10
    first["gt_boxes"][2, 7:9] = np.nan  # a single annotation: the devkit cannot estimate a velocity
    first["sweeps"] = [dict(first["sweeps"][-1], transform_matrix=None, time_lag=0)] * (MAX_SWEEPS - 1)  # scene start
    first["timestamp"] = int(round(first["timestamp"] * 1e6))  # a file with microseconds
    first["lidar_path"] = "/data/nuscenes/" + first["lidar_path"]
    test_split = infos[1]
    for key in ("gt_boxes", "gt_boxes_velocity", "gt_names", "gt_boxes_token", "num_lidar_pts", "num_radar_pts"):
        del test_split[key]
    a, b = read_openpcdet_infos(_write(tmp_path, infos))
    assert a["gt_labels"][1] == -1 and a["gt_names"][1] == "other" and a["gt_labels"][0] >= 0
    assert not a["velocity_valid"][2] and np.all(a["gt_boxes"][2, 7:9] == 0) and a["velocity_valid"][[0, 1, 3]].all()
    assert a["sweeps"] == []
    assert a["timestamp"] == pytest.approx(openpcdet[0]["timestamp"], abs=1e-6)
    assert a["lidar_path"] == openpcdet[0]["lidar_path"]
    assert b["gt_boxes"].shape == (0, 9) and b["gt_boxes"].dtype == np.float32
    for key in ("gt_labels", "num_lidar_pts", "num_radar_pts", "visibility"):
        assert b[key].shape == (0,) and b[key].dtype == np.int64
    assert b["valid_flag"].dtype == b["velocity_valid"].dtype == np.bool_ and b["gt_names"] == b["ann_tokens"] == []
    assert len(b["sweeps"]) == 10 and len(b["cams"]) == 6


def test_schema_matches_the_legacy_reader(synthetic, openpcdet, tmp_path):
    """The same samples written as a legacy (mmdetection3d v0.x) file read to the same records."""
    from dgfusion.data import read_legacy_infos

    _, nusc, _ = synthetic
    legacy = []
    for info in openpcdet:
        sd = nusc.get("sample_data", nusc.get("sample", info["token"])["data"]["LIDAR_TOP"])
        cs, pose = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
        boxes = info["gt_boxes"]
        real = [s for s in info["sweeps"] if s["transform_matrix"] is not None]
        real = [s for k, s in enumerate(real) if all(s is not t for t in real[:k])]
        legacy.append(
            {
                "token": info["token"],
                "lidar_path": "./data/nuscenes/" + info["lidar_path"],
                "timestamp": sd["timestamp"],
                "lidar2ego_translation": cs["translation"],
                "lidar2ego_rotation": cs["rotation"],
                "ego2global_translation": pose["translation"],
                "ego2global_rotation": pose["rotation"],
                "sweeps": [
                    {
                        "data_path": s["lidar_path"],
                        "sensor2lidar_rotation": s["transform_matrix"][:3, :3],
                        "sensor2lidar_translation": s["transform_matrix"][:3, 3],
                        "timestamp": nusc.get("sample_data", s["sample_data_token"])["timestamp"],
                    }
                    for s in real
                ],
                "cams": info["cams"],
                "gt_boxes": np.concatenate([boxes[:, :3], boxes[:, [4, 3, 5]], -boxes[:, 6:7] - np.pi / 2], axis=1),
                "gt_velocity": boxes[:, 7:9],
                "gt_names": info["gt_names"],
                "gt_boxes_token": info["gt_boxes_token"],
                "num_lidar_pts": info["num_lidar_pts"],
                "num_radar_pts": info["num_radar_pts"],
            }
        )
    from_legacy = read_legacy_infos(_write(tmp_path, {"infos": legacy}, "legacy.pkl"))
    for got, want in zip(read_openpcdet_infos(_write(tmp_path, openpcdet)), from_legacy):
        assert_same_record(got, dict(want, ann_tokens=got["ann_tokens"]))  # legacy files keep no annotation tokens


def _broken(openpcdet, edit):
    infos = pickle.loads(pickle.dumps(openpcdet[:2]))
    edit(infos)
    return infos


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda i: i[1].pop("token"), r"list\[1\]: missing field 'token'"),
        (lambda i: i[0].pop("ref_from_car"), r"list\[0\]: missing field 'ref_from_car'"),
        (lambda i: i[0]["sweeps"][0].pop("transform_matrix"), r"list\[0\]: missing field 'transform_matrix'"),
        (lambda i: i[1]["cams"]["CAM_BACK"].pop("sensor2lidar_rotation"), r"list\[1\]: missing field 'sensor2lidar_rotation'"),
        (lambda i: i[1].__setitem__("gt_boxes", i[1]["gt_boxes"][:, :7]), r"list\[1\]: gt_boxes has shape \(\d+, 7\), expected \(N, 9\)"),
        (lambda i: i[0].__setitem__("gt_names", i[0]["gt_names"][:-1]), r"list\[0\]: (\d+) gt_boxes for (?!\1)\d+ gt_names"),
        (lambda i: i[0].__setitem__("num_lidar_pts", i[0]["num_lidar_pts"][:-1]), r"list\[0\].*num_lidar_pts has"),
        (lambda i: i[0].__setitem__("car_from_global", np.eye(3)), r"list\[0\]: car_from_global must be a 4x4 matrix"),
        (lambda i: i[1]["sweeps"][3].__setitem__("transform_matrix", np.eye(3)), r"list\[1\]: sweeps\[3\].transform_matrix"),
        (lambda i: i[0]["gt_boxes"].__setitem__((2, 4), 0.0), r"list\[0\].*box 2 has a non-positive"),
        (lambda i: i.append("not a dict"), r"list\[2\]: expected a dict, got a str"),
    ],
)
def test_bad_input_names_the_file_and_the_field(openpcdet, tmp_path, edit, message):
    path = _write(tmp_path, _broken(openpcdet, edit), "broken.pkl")
    with pytest.raises(ValueError, match=rf"broken\.pkl.*{message}"):
        read_openpcdet_infos(path)


def test_not_an_openpcdet_file(tmp_path, openpcdet):
    with pytest.raises(ValueError, match=r"legacy\.pkl: not an OpenPCDet .*got a dict"):
        read_openpcdet_infos(_write(tmp_path, {"infos": openpcdet}, "legacy.pkl"))
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        read_openpcdet_infos(tmp_path / "nope.pkl")
