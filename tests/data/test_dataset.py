"""``NuScenesDataset`` on a small synthetic nuScenes-format set."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from dgfusion.conventions import CAMERA_NAMES
from dgfusion.data import DataConfig, NuScenesDataset, VoxelConfig, create_infos, load_points, validate_records
from dgfusion.data.augment import box_corners, project_points
from dgfusion.data.records import INFO_FORMAT, INFO_SCHEMA
from dgfusion.data.sampling import cbgs_indices
from dgfusion.structures import Batch, collate

VOXEL = VoxelConfig(point_cloud_range=(-40.0, -40.0, -5.0, 40.0, 40.0, 3.0), voxel_size=(0.2, 0.2, 0.4), max_voxels_eval=30000)


@pytest.fixture(scope="session")
def root_and_infos(tmp_path_factory):
    from dgfusion.data.synthetic import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("syn_dataset"), scenes=2, samples_per_scene=2, seed=5, objects_per_scene=20)
    return root, create_infos(root, "v1.0-mini", "all")


def data_config(**kw):
    kw.setdefault("image_size", (64, 176))
    kw.setdefault("cbgs", False)
    return DataConfig(**kw)


def _expected_points(root, info, num_sweeps, radius=1.0):
    """Reference aggregation: keyframe + the most recent sweeps, written out longhand."""
    clouds = []
    frames = [(info["lidar_path"], np.eye(4), 0.0)]
    frames += [(s["path"], s["sensor2lidar"], s["time_lag"]) for s in info["sweeps"][: num_sweeps - 1]]
    for path, m, lag in frames:
        p = np.fromfile(root / path, dtype=np.float32).reshape(-1, 5).astype(np.float64)
        p = p[~((np.abs(p[:, 0]) < radius) & (np.abs(p[:, 1]) < radius))]
        xyz = p[:, :3] @ m[:3, :3].T + m[:3, 3]
        clouds.append(np.column_stack((xyz, p[:, 3], np.full(len(p), lag))))
    pts = np.concatenate(clouds)
    lo, hi = np.array(VOXEL.point_cloud_range[:3]), np.array(VOXEL.point_cloud_range[3:])
    return pts[np.all((pts[:, :3] > lo) & (pts[:, :3] < hi), axis=1)]


def test_eval_sample_contents(root_and_infos):
    root, infos = root_and_infos
    ds = NuScenesDataset(infos, root, data_config(), VOXEL, training=False)
    assert len(ds) == len(infos)
    s = ds[1]
    info = infos[1]
    expected = _expected_points(root, info, 10)
    assert s.points.shape == (len(expected), 5) and s.points.dtype == torch.float32
    np.testing.assert_allclose(s.points.numpy(), expected, atol=1e-4)
    assert s.images.shape == (6, 3, 64, 176) and abs(float(s.images.mean())) < 3
    for t in (s.camera_intrinsics, s.camera2lidar, s.lidar2image, s.img_aug_matrix):
        assert t.shape == (6, 4, 4)
    for k, name in enumerate(CAMERA_NAMES):
        np.testing.assert_allclose(s.lidar2image[k].numpy(), info["cams"][name]["lidar2image"], rtol=1e-5, atol=1e-3)
    assert torch.equal(s.lidar_aug_matrix, torch.eye(4))
    keep = (info["gt_labels"] >= 0) & (np.abs(info["gt_boxes"][:, 0]) < 40) & (np.abs(info["gt_boxes"][:, 1]) < 40)
    np.testing.assert_array_equal(s.meta["box_index"], np.flatnonzero(keep))
    np.testing.assert_array_equal(s.gt_boxes.numpy(), info["gt_boxes"][keep])
    assert s.meta["hardness"] == [info["hardness"][i] for i in np.flatnonzero(keep)]
    np.testing.assert_array_equal(s.meta["num_lidar_pts"], info["num_lidar_pts"][keep])
    assert s.meta["token"] == info["token"] and s.meta["ego2global"].shape == (4, 4)
    # Voxels are the Rust op's on exactly these points.
    from dgfusion.ops import voxelize

    voxels, coords, num = voxelize(s.points.numpy(), VOXEL.voxel_size, VOXEL.point_cloud_range, VOXEL.max_points_per_voxel, VOXEL.max_voxels_eval)
    np.testing.assert_array_equal(s.voxel_coords.numpy(), coords)
    np.testing.assert_array_equal(s.voxels.numpy(), voxels)
    assert 0 < int(s.voxel_num_points.sum()) <= len(s.points) and int(s.voxel_num_points.max()) <= VOXEL.max_points_per_voxel
    # Evaluation is deterministic; one sweep means the keyframe alone.
    assert torch.equal(ds[1].points, s.points) and torch.equal(ds[1].images, s.images)
    one = NuScenesDataset(infos, root, data_config(num_sweeps=1), VOXEL, training=False)[1]
    assert torch.all(one.points[:, 4] == 0) and len(one.points) == len(_expected_points(root, info, 1))


def test_training_augmentation_keeps_boxes_on_their_pixels_and_points(root_and_infos):
    root, infos = root_and_infos
    cfg = data_config(num_sweeps=1)
    ev = NuScenesDataset(infos, root, cfg, VOXEL, training=False)
    tr = NuScenesDataset(infos, root, cfg, VOXEL, training=True, seed=11)
    checked = 0
    for epoch in range(3):
        tr.set_epoch(epoch)
        for i in range(len(tr)):
            a, b = tr[i], ev[i]
            assert not torch.equal(a.lidar_aug_matrix, torch.eye(4))
            aug = a.lidar_aug_matrix.double().numpy()
            # Points: the augmented cloud maps back onto the (unfiltered) keyframe cloud.
            back = (a.points[:, :3].double().numpy() - aug[:3, 3]) @ np.linalg.inv(aug[:3, :3]).T
            raw, _ = load_points(infos[i], root, 1, 1.0, None)
            dist, _ = cKDTree(raw[:, :3]).query(back)
            assert dist.max() < 1e-3
            # Boxes: training keeps valid ones and their corners land on the same pixels as the info's box.
            assert np.all(infos[i]["valid_flag"][a.meta["box_index"]])
            for k in range(6):
                m_a, m_b = a.img_aug_matrix[k].double().numpy(), b.img_aug_matrix[k].double().numpy()
                l2i = a.lidar2image[k].double().numpy()
                for r, j in enumerate(a.meta["box_index"]):
                    after = project_points(box_corners(a.gt_boxes[r : r + 1].numpy())[0], l2i, m_a, aug)
                    before = project_points(box_corners(infos[i]["gt_boxes"][j : j + 1])[0], l2i, m_b, np.eye(4))
                    expected = before @ (m_a @ np.linalg.inv(m_b))[:3, :3].T + (m_a @ np.linalg.inv(m_b))[:3, 3]
                    # Corners in front of the camera, near the image: flips reorder corners, so match as sets.
                    near = (before[:, 2] > 1.0) & (np.abs(expected[:, 0]) < 400) & (np.abs(expected[:, 1]) < 200)
                    if not near.any():
                        continue
                    d = np.linalg.norm(expected[near][:, None, :2] - after[None, :, :2], axis=-1)
                    assert d.min(axis=1).max() < 0.05
                    checked += 1
    assert checked > 50
    # Same seed, epoch and index: same draw, whatever the order of access.
    fresh = NuScenesDataset(infos, root, cfg, VOXEL, training=True, seed=11)
    fresh.set_epoch(2)
    assert torch.equal(fresh[i].lidar_aug_matrix, a.lidar_aug_matrix) and torch.equal(fresh[i].images, a.images)
    fresh.set_epoch(1)
    assert not torch.equal(fresh[i].lidar_aug_matrix, a.lidar_aug_matrix)


def test_training_sweeps_are_a_random_subset(root_and_infos):
    root, infos = root_and_infos
    tr = NuScenesDataset(infos, root, data_config(num_sweeps=4), VOXEL, training=True)
    lags = {round(float(t), 3) for t in torch.unique(tr[1].points[:, 4])}
    stored = {round(s["time_lag"], 3) for s in infos[1]["sweeps"]}
    assert 0.0 in lags and len(lags) == 4 and lags - {0.0} <= stored


def test_cbgs_subset_and_collate_in_a_worker(root_and_infos):
    root, infos = root_and_infos
    ds = NuScenesDataset(infos, root, data_config(cbgs=True), VOXEL, training=True, seed=3)
    np.testing.assert_array_equal(ds.indices, cbgs_indices(infos, 3))
    assert len(NuScenesDataset(infos, root, data_config(subset="25%"), VOXEL, training=True)) == 1
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=1, collate_fn=collate)
    batch = next(iter(loader))
    assert isinstance(batch, Batch) and batch.images.shape == (2, 6, 3, 64, 176)
    assert set(batch.voxel_coords[:, 0].tolist()) == {0, 1}


@pytest.fixture()
def broken_root(root_and_infos, tmp_path):
    """A data root sharing the synthetic files, plus a folder for broken ones."""
    root, infos = root_and_infos
    for entry in root.iterdir():
        (tmp_path / entry.name).symlink_to(entry)
    (tmp_path / "broken").mkdir()
    return tmp_path, copy.deepcopy(infos[:1])


def _dataset(root, infos):
    return NuScenesDataset(infos, root, data_config(), VOXEL, training=False)


def test_missing_and_broken_lidar_files(broken_root):
    root, infos = broken_root
    infos[0]["lidar_path"] = "broken/missing.pcd.bin"
    with pytest.raises(FileNotFoundError, match="broken/missing.pcd.bin"):
        _dataset(root, infos)[0]
    (root / "broken" / "empty.pcd.bin").write_bytes(b"")
    infos[0]["lidar_path"] = "broken/empty.pcd.bin"
    with pytest.raises(ValueError, match="empty.pcd.bin is an empty scan"):
        _dataset(root, infos)[0]
    np.zeros(7, dtype=np.float32).tofile(root / "broken" / "short.pcd.bin")
    infos[0]["lidar_path"] = "broken/short.pcd.bin"
    with pytest.raises(ValueError, match="short.pcd.bin holds 28 bytes"):
        _dataset(root, infos)[0]
    # 1001 bytes: 50 whole points and a stray byte, which np.fromfile alone would drop.
    (root / "broken" / "odd.pcd.bin").write_bytes(np.zeros(250, np.float32).tobytes() + b"\0")
    infos[0]["lidar_path"] = "broken/odd.pcd.bin"
    with pytest.raises(ValueError, match="odd.pcd.bin holds 1001 bytes"):
        _dataset(root, infos)[0]


def test_empty_sweep_is_skipped_with_a_warning(broken_root):
    root, infos = broken_root
    (root / "broken" / "empty.pcd.bin").write_bytes(b"")
    full = _dataset(root, infos)[0]
    infos[0]["sweeps"][0]["path"] = "broken/empty.pcd.bin"
    with pytest.warns(UserWarning, match="skipping empty LiDAR sweep"):
        s = _dataset(root, infos)[0]
    assert s.meta["num_sweeps_used"] == full.meta["num_sweeps_used"] - 1
    lag = infos[0]["sweeps"][0]["time_lag"]
    assert not torch.any(torch.isclose(s.points[:, 4], torch.tensor(lag)))


def test_broken_images_and_cameras(broken_root):
    root, infos = broken_root
    (root / "broken" / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    infos[0]["cams"]["CAM_BACK"]["path"] = "broken/bad.jpg"
    with pytest.raises(ValueError, match="bad.jpg could not be decoded"):
        _dataset(root, infos)[0]
    good = root / infos[0]["cams"]["CAM_FRONT"]["path"]
    (root / "broken" / "truncated.jpg").write_bytes(good.read_bytes()[:200])
    infos[0]["cams"]["CAM_BACK"]["path"] = "broken/truncated.jpg"
    with pytest.raises(ValueError, match="truncated.jpg could not be decoded"):
        _dataset(root, infos)[0]
    infos[0]["cams"]["CAM_BACK"]["path"] = "broken/nope.jpg"
    with pytest.raises(FileNotFoundError, match="nope.jpg"):
        _dataset(root, infos)[0]
    del infos[0]["cams"]["CAM_BACK"]
    with pytest.raises(ValueError, match="camera CAM_BACK missing"):
        _dataset(root, infos)[0]


def _info_file(root, infos):
    """``infos`` as an info file of ours, written as is (no check on the way out)."""
    path = root / "broken" / "infos.pkl"
    path.write_bytes(pickle.dumps({"metadata": {"format": INFO_FORMAT, "schema": INFO_SCHEMA}, "infos": infos}))
    return path


def test_bad_records_are_refused_up_front(broken_root):
    # Records are checked where they enter: reading a file, or validate_records for records built by hand.
    root, infos = broken_root
    infos[0]["gt_boxes"] = infos[0]["gt_boxes"].copy()
    infos[0]["gt_boxes"][2, 4] = -1.0
    with pytest.raises(ValueError, match=f"sample {infos[0]['token']}.*box 2"):
        _dataset(root, _info_file(root, infos))
    with pytest.raises(ValueError, match=f"sample {infos[0]['token']}.*box 2"):
        validate_records(infos)
    infos[0]["gt_boxes"][2, 4] = 1.0
    labels = infos[0]["gt_labels"]
    infos[0]["gt_labels"] = labels[:-1]
    with pytest.raises(ValueError, match="gt_labels has"):
        _dataset(root, _info_file(root, infos))
    with pytest.raises(ValueError, match="gt_labels has"):
        validate_records(infos)
    infos[0]["gt_labels"] = labels
    with pytest.raises(ValueError, match="no records"):
        _dataset(root, [])
    with pytest.raises(ValueError, match="num_sweeps"):
        NuScenesDataset(infos, root, data_config(num_sweeps=0), VOXEL, training=False)
