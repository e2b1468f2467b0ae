"""GT-sampling: the database file format, collision-free pasting, point/box consistency, the fade."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dgfusion import ops
from dgfusion.config import get_config
from dgfusion.conventions import CLASS_TO_LABEL
from dgfusion.data.config import GTSamplingConfig
from dgfusion.data.gt_sampling import (
    GTDatabase,
    GTSampler,
    gt_sampling_epochs,
    load_gt_database,
    points_in_boxes,
    write_gt_database,
)

CAR, PED = CLASS_TO_LABEL["car"], CLASS_TO_LABEL["pedestrian"]


def _box(x, y, dx=4.0, dy=2.0, yaw=0.0, z=0.0, dz=1.5):
    return np.array([x, y, z, dx, dy, dz, yaw, 0.0, 0.0], dtype=np.float32)


def _cloud_in(box: np.ndarray, n: int, rng) -> np.ndarray:
    """``n`` points strictly inside ``box`` (box frame draws, rotated into place), 5 columns."""
    local = rng.uniform(-0.45, 0.45, size=(n, 3)) * box[3:6]
    c, s = math.cos(box[6]), math.sin(box[6])
    xyz = np.stack((c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]), axis=1) + box[:3]
    return np.concatenate((xyz, rng.uniform(size=(n, 1)), np.zeros((n, 1))), axis=1).astype(np.float32)


def _database(boxes, labels, counts, seed=0) -> GTDatabase:
    rng = np.random.default_rng(seed)
    clouds = [_cloud_in(b, n, rng) for b, n in zip(boxes, counts)]
    rel = [c - np.r_[b[:3], 0, 0].astype(np.float32) for c, b in zip(clouds, boxes)]
    return GTDatabase(
        boxes=np.stack(boxes), labels=np.asarray(labels, np.int64), num_points=np.asarray(counts, np.int64),
        offsets=np.concatenate(([0], np.cumsum(counts))).astype(np.int64), points=np.concatenate(rel),
        sample_tokens=np.array([f"s{i}" for i in range(len(boxes))]), instance_tokens=np.array([""] * len(boxes)),
        num_sweeps=3, close_radius=1.0,
    )  # fmt: skip


def test_points_in_boxes_rotated_by_hand():
    box = _box(10.0, 5.0, dx=4.0, dy=2.0, yaw=math.pi / 2)  # long side along +y after the turn
    pts = np.array([[10.0, 6.9, 0.0], [10.0, 7.1, 0.0], [10.9, 5.0, 0.0], [11.1, 5.0, 0.0], [10.0, 5.0, 0.76]])
    assert points_in_boxes(pts, box[None]).ravel().tolist() == [True, False, True, False, False]
    assert points_in_boxes(pts, np.zeros((0, 9))).shape == (5, 0)


def test_paste_is_collision_free_and_boxes_hold_exactly_their_points():
    rng = np.random.default_rng(1)
    # database: cars on a row (x = 0, 10, ..., 70) and pedestrians; car 2 overlaps a scan box, cars 4 and 5 each other
    cars = [_box(10.0 * i, 20.0, yaw=0.3 * i) for i in range(8)]
    cars[5] = _box(41.0, 20.5, yaw=0.2)  # overlaps car 4 at (40, 20)
    peds = [_box(5.0 * i, -20.0, dx=0.8, dy=0.8, dz=1.8) for i in range(4)]
    db = _database(cars + peds, [CAR] * 8 + [PED] * 4, [30] * 12)
    scan_boxes = np.stack([_box(20.5, 20.3, yaw=1.0), _box(-30.0, 0.0)])  # the first overlaps database car 2
    scan_labels = np.array([CAR, CAR])
    scan = np.concatenate([_cloud_in(b, 50, rng) for b in scan_boxes] + [_cloud_in(_box(0, 0, 120, 120, 0, 0, 4), 3000, rng)])
    groups = [0] * 10
    groups[CAR], groups[PED] = 10, 2  # ask for all 8 cars (10 - 2 in the scan), 2 of 4 pedestrians
    sampler = GTSampler(db, GTSamplingConfig(enabled=True, sample_groups=tuple(groups), min_points=(5,) * 10))
    for seed in range(5):
        out = sampler.paste(scan, scan_boxes, scan_labels, np.random.default_rng(seed))
        pasted_cars = out.boxes[out.labels == CAR]
        assert (out.labels == PED).sum() == 2
        # 8 drawn cars: car 2 hits the scan box, cars 4 and 5 hit each other -> 5 pasted
        assert len(pasted_cars) == 5
        assert not any(np.allclose(b, cars[i]) for b in pasted_cars for i in (2, 4, 5))
        everything = np.concatenate((scan_boxes, out.boxes))
        iou = ops.boxes_iou_bev(everything, everything)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0
        member = points_in_boxes(out.points, out.boxes)
        assert member.sum(axis=0).tolist() == out.num_points.tolist() == [30] * len(out.boxes)
        # the points in a pasted box are exactly its database points; the scan's points there were removed
        for k, box in enumerate(out.boxes):
            i = int(np.flatnonzero(np.all(db.boxes == box, axis=1))[0])
            assert np.allclose(np.sort(out.points[member[:, k]], axis=0), np.sort(db.object_points(i), axis=0), atol=1e-5)
        removed = points_in_boxes(scan, out.boxes).any(axis=1)
        assert len(out.points) == len(scan) - removed.sum() + out.num_points.sum()
        assert points_in_boxes(out.points, scan_boxes).sum() == points_in_boxes(scan, scan_boxes).sum()  # scan objects intact


def test_limit_whole_scene_and_min_points():
    cars = [_box(10.0 * i, 20.0) for i in range(4)]
    db = _database(cars, [CAR] * 4, [3, 8, 8, 8])  # car 0 has fewer than 5 points
    groups = tuple(3 if c == CAR else 0 for c in range(10))
    sampler = GTSampler(db, GTSamplingConfig(enabled=True, sample_groups=groups))
    scan = np.zeros((0, 5), np.float32)
    for seed in range(10):
        out = sampler.paste(scan, np.zeros((0, 9)), np.zeros(0, np.int64), np.random.default_rng(seed))
        assert len(out.boxes) == 3 and not any(np.allclose(b, cars[0]) for b in out.boxes)
    two_cars = np.stack([_box(0.0, -40.0), _box(10.0, -40.0)])
    out = sampler.paste(scan, two_cars, np.array([CAR, CAR]), np.random.default_rng(0))
    assert len(out.boxes) == 1  # filled up to 3 cars in the scene
    free = GTSampler(db, GTSamplingConfig(enabled=True, sample_groups=groups, limit_whole_scene=False))
    assert len(free.paste(scan, two_cars, np.array([CAR, CAR]), np.random.default_rng(0)).boxes) == 3


def test_database_files_round_trip_and_are_data_only(tmp_path):
    db = _database([_box(1.0, 2.0), _box(9.0, 2.0, dx=0.8, dy=0.8)], [CAR, PED], [12, 7])
    path = write_gt_database(db, tmp_path / "db")
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "objects.npz", "points.npy"]
    back = load_gt_database(path)  # np.load with allow_pickle=False throughout
    for key in ("boxes", "labels", "num_points", "offsets", "sample_tokens"):
        assert np.array_equal(getattr(back, key), getattr(db, key)), key
    assert np.array_equal(back.object_points(1), db.object_points(1))
    meta = json.loads((path / "meta.json").read_text())
    assert meta["objects_per_class"]["car"] == 1 and meta["num_points"] == 19
    (path / "meta.json").write_text(json.dumps({**meta, "format": "other"}))
    with pytest.raises(ValueError, match="not a dgfusion-gt-database"):
        load_gt_database(path)
    with pytest.raises(FileNotFoundError, match="create-gt-database"):
        load_gt_database(tmp_path / "absent")


def test_fade_counts_the_run_s_own_epochs():
    cfg = get_config("transfusion_l_paper")
    assert gt_sampling_epochs(cfg, steps_per_epoch=100) == 15  # 20 epochs, off for the last 5
    cfg.train.max_steps = 750  # a run cut to 8 epochs fades over its own last 5
    assert gt_sampling_epochs(cfg, steps_per_epoch=100) == 3
    with pytest.raises(ValueError, match="data.gt_sampling.sample_groups"):
        GTSamplingConfig(sample_groups=(1, 2))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from dgfusion.data.gt_sampling import create_gt_database
    from dgfusion.data.synthetic import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("syn_gt") / "data", scenes=2, samples_per_scene=2, seed=4, objects_per_scene=20,
                        azimuth_steps=540, sweep_azimuth_steps=180, progress=False)  # fmt: skip
    create_gt_database(root, split="train", num_sweeps=3, progress=False)
    return root


def test_dataset_pastes_in_training_until_the_fade(synthetic):
    from dgfusion.engine.data import build_dataset

    cfg = get_config("transfusion_l_small")
    ds = build_dataset(cfg, synthetic, None, split="train", training=True)
    plain_cfg = get_config("transfusion_l_small")
    plain_cfg.data.gt_sampling.enabled = False
    plain = build_dataset(plain_cfg, synthetic, None, split="train", training=True)
    sample = ds[0]
    assert len(sample.images) == 0 and sample.lidar2image.shape == (0, 4, 4)  # LiDAR-only: no cameras read
    pasted = np.asarray(sample.meta["box_index"]) < 0
    assert pasted.any() and len(sample.gt_boxes) > len(plain[0].gt_boxes)
    # the augmented pasted boxes still hold their database points (the similarity moved both alike)
    member = points_in_boxes(sample.points.numpy(), sample.gt_boxes.numpy()[pasted])
    inside_range = member.sum(axis=0)
    assert np.all(inside_range <= np.asarray(sample.meta["num_lidar_pts"])[pasted])
    assert np.all(inside_range > 0)
    assert set(sample.meta["gt_names"]) <= set(CLASS_TO_LABEL)
    ds.gt_sampling_epochs = 1
    ds.set_epoch(1)  # the fade: no pasting from this epoch on
    assert (np.asarray(ds[0].meta["box_index"]) >= 0).all()
    cfg.data.num_sweeps = 5
    with pytest.raises(ValueError, match="--num-sweeps 5"):
        build_dataset(cfg, synthetic, None, split="train", training=True)
