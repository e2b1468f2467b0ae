"""Info records from a nuScenes root through the devkit: a synthetic set and the Lyft tables."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from pyquaternion import Quaternion

from dgfusion import cli
from dgfusion.data import create_infos, load_infos
from dgfusion.data.records import RECORD_KEYS

VERSION = "v1.0-mini"


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    from dgfusion.data.synthetic import make_dataset

    return make_dataset(tmp_path_factory.mktemp("syn_infos"), scenes=2, samples_per_scene=2, seed=3, objects_per_scene=20)


@pytest.fixture(scope="session")
def nusc_and_infos(synthetic_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(VERSION, str(synthetic_root), verbose=False), create_infos(synthetic_root, VERSION, "all")


def _points_in_box(points, box):
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = math.cos(box[6]), math.sin(box[6])
    lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


def test_boxes_match_the_devkit_sensor_frame_boxes(nusc_and_infos):
    nusc, infos = nusc_and_infos
    assert len(infos) == 4
    for info in infos:
        assert set(info) == set(RECORD_KEYS)
        _, devkit_boxes, _ = nusc.get_sample_data(info["lidar_token"])
        assert [b.token for b in devkit_boxes] == info["ann_tokens"]
        sd = nusc.get("sample_data", info["lidar_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        to_lidar = Quaternion(cs["rotation"]).inverse * Quaternion(pose["rotation"]).inverse
        for box, ref, token in zip(info["gt_boxes"], devkit_boxes, info["ann_tokens"]):
            np.testing.assert_allclose(box[:3], ref.center, atol=1e-4)
            np.testing.assert_allclose(box[3:6], ref.wlh[[1, 0, 2]], rtol=1e-5)
            yaw_error = (box[6] - ref.orientation.yaw_pitch_roll[0] + math.pi) % (2 * math.pi) - math.pi
            assert abs(yaw_error) < 1e-5
            velocity = nusc.box_velocity(token)
            if np.all(np.isfinite(velocity)):
                np.testing.assert_allclose(box[7:9], to_lidar.rotate(velocity)[:2], atol=1e-4)
            else:
                assert np.all(box[7:9] == 0)


def test_labels_hardness_and_counts(nusc_and_infos, synthetic_root):
    nusc, infos = nusc_and_infos
    for info in infos:
        sample = nusc.get("sample", info["token"])
        anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        assert info["hardness"] == [a["dgfusion_hardness"] for a in anns]
        assert info["visibility"].tolist() == [int(a["visibility_token"]) for a in anns]
        for label, name, ann in zip(info["gt_labels"], info["gt_names"], anns):
            category = ann["category_name"]  # e.g. vehicle.car -> car (label 0)
            expected = {"vehicle.car": 0, "vehicle.truck": 1, "vehicle.construction": 2, "vehicle.bus.rigid": 3,
                        "vehicle.trailer": 4, "movable_object.barrier": 5, "vehicle.motorcycle": 6,
                        "vehicle.bicycle": 7, "human.pedestrian.adult": 8, "human.pedestrian.child": 8,
                        "human.pedestrian.construction_worker": 8, "human.pedestrian.police_officer": 8,
                        "vehicle.bus.bendy": 3, "movable_object.trafficcone": 9}.get(category, -1)  # fmt: skip
            assert label == expected
        # num_lidar_pts is what the generator counted in the keyframe scan: our boxes reproduce it.
        points = np.fromfile(synthetic_root / info["lidar_path"], dtype=np.float32).reshape(-1, 5)
        counts = np.array([_points_in_box(points, b).sum() for b in info["gt_boxes"].astype(np.float64)])
        assert np.mean(np.abs(counts - info["num_lidar_pts"]) <= 1) >= 0.95
    assert {h for info in infos for h in info["hardness"]} <= {"easy", "lidar_hard", "camera_hard"}


def test_sweeps_move_static_objects_onto_their_keyframe_boxes(nusc_and_infos, synthetic_root):
    """Points of a static object in an old sweep land in the keyframe box only with sensor2lidar applied."""
    _, infos = nusc_and_infos
    # 20 Hz scans, most recent first; the second keyframe reaches back past the first (max 10).
    assert [len(i["sweeps"]) for i in infos] == [9, 10, 9, 10]
    info = infos[0]
    lags = [s["time_lag"] for s in info["sweeps"]]
    np.testing.assert_allclose(lags, 0.05 * np.arange(1, 10), atol=1e-3)
    with_transform = without = 0
    for info in infos:
        sweep = info["sweeps"][8]  # 0.45 s before the keyframe
        raw = np.fromfile(synthetic_root / sweep["path"], dtype=np.float32).reshape(-1, 5).astype(np.float64)
        moved = raw[:, :3] @ sweep["sensor2lidar"][:3, :3].T + sweep["sensor2lidar"][:3, 3]
        static = [b.astype(np.float64) for b, n, ok in zip(info["gt_boxes"], info["num_lidar_pts"], info["velocity_valid"])
                  if n > 10 and ok and np.hypot(b[7], b[8]) < 0.01]  # fmt: skip
        with_transform += sum(_points_in_box(moved, b).sum() for b in static)
        without += sum(_points_in_box(raw, b).sum() for b in static)
    assert with_transform > 20 and with_transform > 1.5 * without


def test_cameras_see_fully_visible_boxes(nusc_and_infos, synthetic_root):
    _, infos = nusc_and_infos
    from PIL import Image

    for info in infos:
        assert len(info["cams"]) == 6
        sizes = {n: Image.open(synthetic_root / c["path"]).size for n, c in info["cams"].items()}
        for box, vis in zip(info["gt_boxes"], info["visibility"]):
            if vis != 4:
                continue
            seen = False
            for name, cam in info["cams"].items():
                u, v, d, _ = cam["lidar2image"] @ np.append(box[:3].astype(np.float64), 1.0)
                w, h = sizes[name]
                seen |= d > 0 and 0 <= u / d < w and 0 <= v / d < h
            assert seen
        for cam in info["cams"].values():
            np.testing.assert_allclose(cam["lidar2image"][:3, :3] @ cam["camera2lidar"][:3, :3], cam["intrinsics"], atol=1e-9)


def test_splits_from_the_split_file(synthetic_root):
    splits = json.loads((synthetic_root / "splits.json").read_text())
    train = create_infos(synthetic_root, VERSION, "train")
    val = create_infos(synthetic_root, VERSION, splits["val_split"])
    assert {i["scene_name"] for i in train} == set(splits["train"])
    assert {i["scene_name"] for i in val} == set(splits["val"])
    with pytest.raises(ValueError, match="split.*'nope'"):
        create_infos(synthetic_root, VERSION, "nope")


def test_devkit_splits_without_a_split_file(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    (root / "splits.json").unlink()
    # v1.0-mini: train / val mean the devkit's mini_train / mini_val scene lists.
    from nuscenes.utils.splits import mini_train, mini_val

    train = {i["scene_name"] for i in create_infos(root, VERSION, "train")}
    val = {i["scene_name"] for i in create_infos(root, VERSION, "val")}
    assert train and val and train <= set(mini_train) and val <= set(mini_val)
    with pytest.raises(ValueError, match="has no samples"):
        create_infos(root, VERSION, "test")
    with pytest.raises(ValueError, match="unknown split 'nope'"):
        create_infos(root, VERSION, "nope")


def test_cli_writes_and_load_infos_reads_back(synthetic_root, tmp_path, capsys):
    out = tmp_path / "infos" / "train.pkl"
    assert cli.main(["create-infos", "--data-root", str(synthetic_root), "--version", VERSION, "--split", "train", "--out", str(out)]) == 0
    assert "wrote 2 info records" in capsys.readouterr().out
    loaded = load_infos(out)
    direct = create_infos(synthetic_root, VERSION, "train")
    assert [r["token"] for r in loaded] == [r["token"] for r in direct]
    np.testing.assert_array_equal(loaded[1]["gt_boxes"], direct[1]["gt_boxes"])
    np.testing.assert_array_equal(loaded[1]["sweeps"][3]["sensor2lidar"], direct[1]["sweeps"][3]["sensor2lidar"])


def _copy_tables(root, tmp_path):
    """A data root that shares the sensor files but has its own editable tables."""
    copy = tmp_path / "root"
    copy.mkdir()
    for entry in root.iterdir():
        if entry.name == VERSION:
            shutil.copytree(entry, copy / VERSION)
        else:
            (copy / entry.name).symlink_to(entry)
    return copy


def _edit(root, table, edit):
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


def test_dangling_token_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    _edit(root, "sample_annotation", lambda rows: rows[5].update(instance_token="no-such-instance"))
    with pytest.raises(ValueError, match="no-such-instance"):
        create_infos(root, VERSION, "all")


def test_sample_of_a_missing_scene_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    _edit(root, "sample", lambda rows: rows[1].update(scene_token="lost-scene"))
    with pytest.raises(ValueError, match="'scene' has no token 'lost-scene'"):
        create_infos(root, VERSION, "train")


def test_dangling_sweep_link_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    _edit(root, "sample_data", lambda rows: next(r for r in rows if r["is_key_frame"] and r["prev"]).update(prev="gone"))
    with pytest.raises(ValueError, match="'sample_data' has no token 'gone'.*field 'prev'"):
        create_infos(root, VERSION, "all")


def test_non_positive_box_size_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    holder = {}

    def zero(rows):
        rows[2]["size"] = [1.0, 0.0, 1.0]
        holder["token"] = rows[2]["token"]

    _edit(root, "sample_annotation", zero)
    with pytest.raises(ValueError, match=f"sample_annotation {holder.get('token', '')}.*positive"):
        create_infos(root, VERSION, "all")


def _set(index, **fields):
    return lambda rows: rows[index].update(fields)


@pytest.mark.parametrize(
    "table,edit,match",
    [
        ("sample", lambda rows: rows[1].pop("timestamp"), r"sample.json: record 1 \(token '\w+'\) has no field 'timestamp'"),
        ("sample", _set(0, timestamp="abc"), r"sample.json: record 0 .*field 'timestamp' = 'abc': expected a finite number"),
        ("sample", lambda rows: rows.__setitem__(0, 5), r"sample.json: record 0 is a int, expected an object"),
        ("scene", lambda rows: rows.clear() or rows.append({"scene": "x"}), r"scene.json: record 0 \(no token\) has no field"),
        ("sample_annotation", _set(3, rotation=[0, 0, 0, 0]), r"sample_annotation.json: record 3 .*zero quaternion"),
        ("sample_annotation", _set(0, num_lidar_pts="many"), r"field 'num_lidar_pts' = 'many': expected an integer"),
        ("ego_pose", _set(2, translation=[1.0, 2.0]), r"ego_pose.json: record 2 .*expected 3 finite numbers"),
        ("calibrated_sensor", lambda rows: rows[0].pop("camera_intrinsic"), r"has no field 'camera_intrinsic'"),
        ("calibrated_sensor", _set(0, camera_intrinsic=[[1, 0], [0, 1]]), r"expected a 3 x 3 matrix or \[\]"),
    ],
)
def test_malformed_tables_name_file_record_and_field(synthetic_root, tmp_path, table, edit, match):
    root = _copy_tables(synthetic_root, tmp_path)
    _edit(root, table, edit)
    with pytest.raises(ValueError, match=match):
        create_infos(root, VERSION, "all")


def test_a_table_that_is_not_a_list_or_not_json_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    path = root / VERSION / "sample.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"sample.json: not valid JSON"):
        create_infos(root, VERSION, "all")
    path.write_text(json.dumps({"token": "x"}))
    with pytest.raises(ValueError, match=r"sample.json: expected a list of records, got a dict"):
        create_infos(root, VERSION, "all")


def _nan_first_sweep(r, field):
    r["sweeps"][0][field] = np.full_like(np.asarray(r["sweeps"][0][field], dtype=np.float64), np.nan)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda r: _nan_first_sweep(r, "time_lag"), r"sweeps\[0\]: time_lag must be a finite number"),
        (lambda r: r["sweeps"][0].update(time_lag=-0.05), r"sweeps\[0\]: time_lag -0.05 is negative"),
        (lambda r: _nan_first_sweep(r, "sensor2lidar"), r"sweeps\[0\]: sensor2lidar has non-finite values"),
        (lambda r: r["sweeps"][0].pop("path"), r"sweeps\[0\]: expected a dict with .*missing \['path'\]"),
        (lambda r: r["cams"]["CAM_FRONT"].update(intrinsics=np.eye(3).reshape(9)), r"intrinsics must be a 3x3 matrix"),
        (lambda r: r.update(sweeps=None), r"sweeps must be a list"),
        (lambda r: r.update(cams=None), r"cams must be a dict"),
        (lambda r: r["cams"]["CAM_FRONT"].pop("intrinsics"), r"cams\['CAM_FRONT'\]: .*missing \['intrinsics'\]"),
        (lambda r: r["cams"]["CAM_FRONT"].update(camera2lidar=np.zeros((4, 4))), r"camera2lidar has a singular rotation"),
        (lambda r: r["cams"]["CAM_FRONT"].update(intrinsics=np.eye(2)), r"intrinsics must be a 3x3 matrix"),
        (lambda r: r.update(ego2global=np.full((4, 4), np.inf)), r"ego2global has non-finite values"),
        (lambda r: r["gt_boxes"].__setitem__((0, 7), np.nan), r"box 0 has a non-finite velocity"),
        (lambda r: r["gt_labels"].__setitem__(0, 10), r"gt_labels must be integers in -1..9"),
        (lambda r: r.update(visibility=3), r"visibility has no entries for \d+ boxes"),
        (lambda r: r.update(timestamp=float("nan")), r"timestamp must be a finite number"),
    ],
)
def test_record_checks_name_the_field(nusc_and_infos, edit, match):
    import copy

    from dgfusion.data.records import validate_record

    record = copy.deepcopy(next(r for r in nusc_and_infos[1] if r["sweeps"] and len(r["gt_boxes"])))
    validate_record(record)  # the unedited record passes
    edit(record)
    with pytest.raises(ValueError, match=match):
        validate_record(record, "infos[0]")
    with pytest.raises(ValueError, match=r"infos\[0\]: expected a dict record, got a int"):
        validate_record(3, "infos[0]")


def test_missing_sensor_file_is_named(synthetic_root, tmp_path):
    root = _copy_tables(synthetic_root, tmp_path)
    _edit(root, "sample_data", lambda rows: next(r for r in rows if "CAM_BACK/" in r["filename"]).update(filename="samples/CAM_BACK/missing.jpg"))
    with pytest.raises(FileNotFoundError, match="missing.jpg"):
        create_infos(root, VERSION, "all")
    assert len(create_infos(root, VERSION, "all", check_files=False)) == 4
    with pytest.raises(FileNotFoundError, match="no table folder"):
        create_infos(root, "v1.0-trainval", "all")


def test_lyft_tables_load_and_name_their_missing_files(fixtures_dir):
    root = fixtures_dir / "lyft_tables" / "v1.01-train"
    with pytest.raises(FileNotFoundError, match=r"lidar/host-a101_lidar1_\d+\.bin"):
        create_infos(root, "v1.01-train", "all")
    # Without the file check the truncated tables' dangling annotation links are named.
    with pytest.raises(ValueError, match="'sample_annotation' has no token '4efcc5bd"):
        create_infos(root, "v1.01-train", "all", max_sweeps=0, check_files=False)
