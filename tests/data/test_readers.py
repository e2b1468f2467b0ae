"""Readers of mmdetection3d v1.x and legacy info files, on the real fixtures."""

from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest

from dgfusion.conventions import CLASS_NAMES
from dgfusion.data import load_infos, read_legacy_infos, read_mmdet3d_infos
from dgfusion.data.records import RECORD_KEYS
from dgfusion.data.readers import MMDET3D_NUSCENES_PREFIX, legacy_to_boxes


def points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """Independent numpy count: rotate into the box frame, compare with half sizes (faces inclusive)."""
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = math.cos(box[6]), math.sin(box[6])
    local_x = d[:, 0] * c + d[:, 1] * s
    local_y = -d[:, 0] * s + d[:, 1] * c
    inside = (np.abs(local_x) <= box[3] / 2) & (np.abs(local_y) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)
    return int(inside.sum())


@pytest.fixture(scope="module")
def demo(fixtures_dir):
    path = next((fixtures_dir / "nuscenes_demo").glob("*.pkl"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the demo file is a clean v1.x file: no convention warning
        records = read_mmdet3d_infos(path)
    with path.open("rb") as f:
        raw = pickle.load(f)
    return records, raw, fixtures_dir / "nuscenes_demo"


def test_demo_boxes_reproduce_num_lidar_pts(demo):
    records, _, root = demo
    (record,) = records
    assert set(record) == set(RECORD_KEYS)
    points = np.fromfile(root / record["lidar_path"], dtype=np.float32).reshape(-1, 5)
    boxes = record["gt_boxes"].astype(np.float64)
    assert boxes.shape == (69, 9) and record["gt_boxes"].dtype == np.float32
    counts = np.array([points_in_box(points, b) for b in boxes])
    assert (counts == record["num_lidar_pts"]).sum() >= 61
    # The legacy reading of the same numbers would be a different box: far fewer matches.
    legacy = boxes.copy()
    legacy[:, :7] = legacy_to_boxes(boxes[:, :7])
    assert (np.array([points_in_box(points, b) for b in legacy]) == record["num_lidar_pts"]).sum() < 61


def test_demo_labels_follow_the_file_metainfo_by_name(demo):
    records, raw, _ = demo
    id_to_name = {i: n for n, i in raw["metainfo"]["categories"].items()}
    for inst, label, name in zip(raw["data_list"][0]["instances"], records[0]["gt_labels"], records[0]["gt_names"]):
        file_label = inst["bbox_label_3d"]
        if file_label < 0:
            assert label == -1
        else:
            assert CLASS_NAMES[label] == id_to_name[file_label] == name
    assert (records[0]["gt_labels"] == -1).sum() == sum(i["bbox_label_3d"] == -1 for i in raw["data_list"][0]["instances"])


def test_demo_lidar2image_reproduces_cam_instances(demo):
    """Each per-camera box, moved into the LiDAR frame, is one of the LiDAR boxes and projects to its center_2d."""
    records, raw, _ = demo
    record = records[0]
    centres = record["gt_boxes"][:, :3].astype(np.float64)
    checked = 0
    for cam, instances in raw["data_list"][0]["cam_instances"].items():
        info_cam = record["cams"][cam]
        for inst in instances:
            centre_cam = np.append(np.asarray(inst["bbox_3d"][:3], dtype=np.float64), 1.0)
            centre_lidar = info_cam["camera2lidar"] @ centre_cam
            assert np.min(np.linalg.norm(centres - centre_lidar[:3], axis=1)) < 0.02
            uvd = info_cam["lidar2image"] @ centre_lidar
            np.testing.assert_allclose(uvd[:2] / uvd[2], inst["center_2d"], atol=0.5)
            checked += 1
    assert checked == 84


def test_demo_files_resolve_under_the_fixture_root(demo):
    records, _, root = demo
    assert (root / records[0]["lidar_path"]).is_file()
    assert all((root / c["path"]).is_file() for c in records[0]["cams"].values())
    assert len(records[0]["cams"]) == 6 and records[0]["sweeps"] == []


@pytest.fixture(scope="module")
def parse_files(fixtures_dir):
    root = fixtures_dir / "nuscenes_parse"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        v1 = read_mmdet3d_infos(root / "nus_info.pkl")
    return root, v1, [str(w.message) for w in caught], read_legacy_infos(root / "legacy_v0.x" / "nus_info.pkl")


def test_legacy_reader_converts_second_boxes(parse_files):
    _, _, _, legacy = parse_files
    assert len(legacy) == 2
    # Hand conversion of the first box: [x, y, z, w, l, h, r] = [-7.65..., -8.83..., -1.10..., 1.726, 4.257, 1.489, -1.92179...]
    box = legacy[0]["gt_boxes"][0]
    np.testing.assert_allclose(box[3:6], [4.257, 1.726, 1.489], rtol=1e-6)
    np.testing.assert_allclose(box[6], 1.9217924147937429 - math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(box[7:9], [0.6734445593743792, 0.23470335522790073], rtol=1e-6)
    for r in legacy:
        assert np.all(r["gt_boxes"][:, 6] >= -math.pi) and np.all(r["gt_boxes"][:, 6] < math.pi)
        # Cars are longer than wide once converted (the file's first 10 names cycle through the classes).
        cars = [i for i, n in enumerate(r["gt_names"]) if n == "car"][1:]
        assert np.all(r["gt_boxes"][cars, 3] > r["gt_boxes"][cars, 4])
    assert legacy[0]["valid_flag"][0] == np.False_ and legacy[0]["valid_flag"][1:].all()


def test_legacy_paths_are_relative_to_the_data_root(parse_files):
    root, _, _, legacy = parse_files
    assert legacy[0]["lidar_path"].startswith("samples/LIDAR_TOP/")
    assert (root / legacy[0]["lidar_path"]).is_file()
    assert all((root / s["path"]).is_file() for r in legacy for s in r["sweeps"])
    assert legacy[0]["cams"]["CAM_BACK_LEFT"]["path"].startswith("samples/CAM_BACK_LEFT/")
    lag = legacy[1]["sweeps"][0]["time_lag"]
    assert 0.0 < lag < 0.6


def test_v1x_file_with_legacy_numbers_is_detected_and_matches_legacy(parse_files):
    """The trap: that v1.x file holds SECOND-convention boxes (and negated lidar2cam translations)."""
    _, v1, messages, legacy = parse_files
    assert any("legacy SECOND convention" in m for m in messages)
    assert any("lidar2cam" in m for m in messages)
    for a, b in zip(v1, legacy):
        assert a["token"] == b["token"]
        np.testing.assert_allclose(a["gt_boxes"], b["gt_boxes"], atol=1e-5)
        np.testing.assert_array_equal(a["gt_labels"], b["gt_labels"])
        np.testing.assert_allclose(a["lidar2ego"], b["lidar2ego"], atol=1e-5)
        for cam in b["cams"]:
            np.testing.assert_allclose(a["cams"][cam]["camera2lidar"], b["cams"][cam]["camera2lidar"], atol=1e-5)
            np.testing.assert_allclose(a["cams"][cam]["intrinsics"], b["cams"][cam]["intrinsics"], atol=1e-4)


def test_v1x_forced_order_and_prefixes(parse_files):
    root, v1, _, _ = parse_files
    with pytest.warns(UserWarning, match="lidar2cam"):
        raw = read_mmdet3d_infos(root / "nus_info.pkl", box_order="lwh", data_prefix=MMDET3D_NUSCENES_PREFIX)
    cars = [i for i, n in enumerate(raw[0]["gt_names"]) if n == "car"][1:]
    assert np.all(raw[0]["gt_boxes"][cars, 3] < raw[0]["gt_boxes"][cars, 4])  # read as is: (w, l)
    assert raw[0]["lidar_path"] == "samples/LIDAR_TOP/" + v1[0]["lidar_path"]
    assert (root / raw[0]["lidar_path"]).is_file()
    assert raw[0]["cams"]["CAM_BACK_LEFT"]["path"] == "samples/CAM_BACK_LEFT/" + v1[0]["cams"]["CAM_BACK_LEFT"]["path"]
    with pytest.raises(ValueError, match="box_order"):
        read_mmdet3d_infos(root / "nus_info.pkl", box_order="xyz")


def test_load_infos_dispatches_on_the_layout(demo, parse_files):
    records, _, root = demo
    path = next(root.glob("*.pkl"))
    np.testing.assert_array_equal(load_infos(path)[0]["gt_boxes"], records[0]["gt_boxes"])
    legacy_path = parse_files[0] / "legacy_v0.x" / "nus_info.pkl"
    np.testing.assert_array_equal(load_infos(legacy_path)[1]["gt_boxes"], parse_files[3][1]["gt_boxes"])


def test_bad_info_files(tmp_path, demo):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_infos(tmp_path / "nope.pkl")
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="garbage.pkl"):
        load_infos(garbage)
    wrong = tmp_path / "wrong.pkl"
    wrong.write_bytes(pickle.dumps({"something": 1}))
    with pytest.raises(ValueError, match="wrong.pkl.*'infos' or 'data_list'"):
        load_infos(wrong)
    _, raw, root = demo
    raw = pickle.loads(pickle.dumps(raw))
    raw["data_list"][0]["instances"][3]["bbox_3d"][4] = 0.0  # a zero width
    bad = tmp_path / "zero_size.pkl"
    bad.write_bytes(pickle.dumps(raw))
    with pytest.raises(ValueError, match=r"zero_size.pkl.*data_list\[0\].*box 3"):
        read_mmdet3d_infos(bad)
    del raw["data_list"][0]["lidar_points"]
    bad.write_bytes(pickle.dumps(raw))
    with pytest.raises(ValueError, match="lidar_path"):
        read_mmdet3d_infos(bad)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda r: r["instances"][2].pop("bbox_3d"), r"data_list\[0\]: missing field 'bbox_3d'"),
        (lambda r: r["instances"][2].update(bbox_3d=[1.0] * 6), r"data_list\[0\]: instances' bbox_3d is not an array"),
        (lambda r: r["instances"][2].update(velocity=[1.5]), r"data_list\[0\]: velocities are not an \(69, 2\) array"),
        (lambda r: r["images"]["CAM_FRONT"].update(lidar2cam=np.zeros((4, 4))), r"CAM_FRONT'\]\.lidar2cam has a singular rotation"),
        (lambda r: r["images"]["CAM_FRONT"].pop("cam2img"), r"data_list\[0\]: missing field 'cam2img'"),
        (lambda r: r.update(instances=None), r"data_list\[0\]: malformed record \(TypeError"),
    ],
)
def test_malformed_v1x_records_are_named(tmp_path, demo, edit, match):
    _, raw, _ = demo
    raw = pickle.loads(pickle.dumps(raw))
    edit(raw["data_list"][0])
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps(raw))
    with pytest.raises(ValueError, match=match):
        read_mmdet3d_infos(bad)


def test_legacy_velocities_of_the_wrong_shape_are_refused(tmp_path, parse_files):
    # A transposed (2, M) array used to be reshaped into (M, 2), scrambling the values.
    with (parse_files[0] / "legacy_v0.x" / "nus_info.pkl").open("rb") as f:
        raw = pickle.load(f)
    raw["infos"][0]["gt_velocity"] = np.asarray(raw["infos"][0]["gt_velocity"]).T.copy()
    path = tmp_path / "legacy.pkl"
    path.write_bytes(pickle.dumps(raw))
    with pytest.raises(ValueError, match=r"infos\[0\]: velocities have shape \(2, \d+\), expected \(\d+, 2\)"):
        read_legacy_infos(path)


def test_corrupt_pickles_are_a_named_value_error(tmp_path):
    # Single flipped bytes, seeded: whatever the unpickler trips on, the error names the file.
    from dgfusion.data.readers import read_pickle

    good = pickle.dumps({"infos": [{"a": np.arange(100), "b": "x" * 50}] * 5})
    rng = np.random.default_rng(0)
    path = tmp_path / "flipped.pkl"
    for _ in range(300):
        flipped = bytearray(good)
        flipped[rng.integers(len(flipped))] = rng.integers(256)
        path.write_bytes(bytes(flipped))
        try:
            read_pickle(path)
        except ValueError as exc:
            assert "flipped.pkl" in str(exc)


def test_legacy_missing_field_names_it(tmp_path, parse_files):
    with (parse_files[0] / "legacy_v0.x" / "nus_info.pkl").open("rb") as f:
        raw = pickle.load(f)
    for cam in raw["infos"][0]["cams"].values():  # BEVFusion's name of the same matrix
        cam["camera_intrinsics"] = cam.pop("cam_intrinsic")
    path = tmp_path / "bevfusion.pkl"
    path.write_bytes(pickle.dumps(raw))
    for name, cam in read_legacy_infos(path)[0]["cams"].items():
        np.testing.assert_array_equal(cam["lidar2image"], parse_files[3][0]["cams"][name]["lidar2image"])
    del raw["infos"][1]["lidar2ego_rotation"]
    path = tmp_path / "legacy.pkl"
    path.write_bytes(pickle.dumps(raw))
    with pytest.raises(ValueError, match=r"infos\[1\].*lidar2ego_rotation"):
        read_legacy_infos(path)


def test_dataset_on_the_real_demo_keyframe(demo):
    """The torch dataset reads the real scan and 1600 x 900 images through the mmdet3d records."""
    import torch

    from dgfusion.data import DataConfig, NuScenesDataset, VoxelConfig
    from dgfusion.data.augment import project_points

    records, _, root = demo
    ds = NuScenesDataset(records, root, DataConfig(num_sweeps=10, cbgs=False), VoxelConfig(), training=False)
    s = ds[0]
    assert s.images.shape == (6, 3, 256, 704)
    # BEVFusion's evaluation transform of a 1600 x 900 image: scale 0.465, crop (20, 162).
    np.testing.assert_allclose(s.img_aug_matrix[0, :2].numpy(), [[0.465, 0, 0, -20], [0, 418 / 900, 0, -162]], atol=1e-4)
    assert torch.all(s.points[:, 4] == 0) and s.meta["num_sweeps_used"] == 0  # no sweeps in the fixture
    assert len(s.points) <= 34688 and len(s.voxels) > 1000
    # Boxes ahead of the car project into the augmented CAM_FRONT image (the demo has pedestrians there).
    k = 0  # CAM_FRONT
    centres = project_points(s.gt_boxes[:, :3].numpy(), s.lidar2image[k].numpy(), s.img_aug_matrix[k].numpy(), np.eye(4))
    visible = (centres[:, 2] > 1) & (centres[:, 0] > 0) & (centres[:, 0] < 704) & (centres[:, 1] > 0) & (centres[:, 1] < 256)
    assert visible.sum() >= 5
    assert len(s.gt_boxes) == int(((records[0]["gt_labels"] >= 0) & (np.abs(records[0]["gt_boxes"][:, :2]) < 54).all(axis=1)).sum())
