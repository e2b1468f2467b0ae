"""The synthetic nuScenes-format dataset: devkit compatibility, sensors, hard instances."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

nuscenes = pytest.importorskip("nuscenes")
from nuscenes.eval.detection.config import config_factory  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402
from nuscenes.eval.detection.utils import category_to_detection_name  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils import splits as nus_splits  # noqa: E402
from nuscenes.utils.geometry_utils import points_in_box, view_points  # noqa: E402
from PIL import Image  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from dgfusion import cli  # noqa: E402
from dgfusion.data import nuscenes_splits, synthetic  # noqa: E402
from dgfusion.data.synthetic import scene as sc  # noqa: E402
from dgfusion.data.synthetic import sensors as ss  # noqa: E402
from dgfusion.data.synthetic import tables as tb  # noqa: E402

ARGS = dict(scenes=2, samples_per_scene=3, seed=3, image_size=(96, 176))


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return synthetic.make_dataset(tmp_path_factory.mktemp("synth") / "ds", **ARGS)


@pytest.fixture(scope="module")
def nusc(dataroot) -> NuScenes:
    return NuScenes("v1.0-mini", str(dataroot), verbose=False)


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_devkit_loads_with_linked_tables(nusc, dataroot):
    assert len(nusc.scene) == 2 and len(nusc.sample) == 6
    splits = json.loads((dataroot / "splits.json").read_text())
    assert splits["train"] == ["scene-0061"] and splits["val"] == ["scene-0103"]
    assert nuscenes_splits.MINI_TRAIN == tuple(nus_splits.mini_train) and nuscenes_splits.MINI_VAL == tuple(nus_splits.mini_val)
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        assert len(tokens) == scene["nbr_samples"] == 3 and tokens[-1] == scene["last_sample_token"]
        stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.all(np.diff(stamps) == 500_000)  # 2 Hz keyframes, microseconds
        for t in tokens:
            sample = nusc.get("sample", t)
            assert set(sample["data"]) == {"LIDAR_TOP", *synthetic.CAMERA_NAMES}
            # Nine 20 Hz sweeps before every keyframe, then the previous keyframe.
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            chain = []
            while sd["prev"] and len(chain) < 10:
                sd = nusc.get("sample_data", sd["prev"])
                chain.append(sd)
            assert [c["is_key_frame"] for c in chain[:9]] == [False] * 9
            assert chain[0]["filename"].startswith("sweeps/LIDAR_TOP/")
            assert np.all(np.diff([sample["timestamp"]] + [c["timestamp"] for c in chain]) == -50_000)
            for channel, sd_token in sample["data"].items():
                sd = nusc.get("sample_data", sd_token)
                assert (dataroot / sd["filename"]).is_file()
                q = np.array(nusc.get("ego_pose", sd["ego_pose_token"])["rotation"])
                assert abs(np.linalg.norm(q) - 1.0) < 1e-9
    for inst in nusc.instance:
        anns, token = [], inst["first_annotation_token"]
        while token:
            anns.append(nusc.get("sample_annotation", token))
            token = anns[-1]["next"]
        assert len(anns) == inst["nbr_annotations"] and anns[-1]["token"] == inst["last_annotation_token"]
        assert {a["dgfusion_hardness"] for a in anns} <= {"easy", "lidar_hard", "camera_hard"}
        assert len({a["dgfusion_hardness"] for a in anns}) == 1
    names = {category_to_detection_name(a["category_name"]) for a in nusc.sample_annotation}
    assert names == {"car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle",
                     "bicycle", "pedestrian", "traffic_cone"}
    mask = nusc.map[0]["mask"]
    ego = nusc.get("ego_pose", nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])["ego_pose_token"])
    assert mask.is_on_mask(ego["translation"][0], ego["translation"][1])[0]  # the ego drives on the road


def _gt_as_results(nusc, scene_names: list[str], path: Path) -> None:
    """Write the GT boxes of ``scene_names`` that the devkit keeps (points > 0) as a results JSON."""
    results = {}
    wanted = {s["token"] for s in nusc.scene if s["name"] in scene_names}
    for sample in nusc.sample:
        if sample["scene_token"] not in wanted:
            continue
        boxes = []
        for token in sample["anns"]:
            a = nusc.get("sample_annotation", token)
            name = category_to_detection_name(a["category_name"])
            if name is None or a["num_lidar_pts"] + a["num_radar_pts"] == 0:
                continue  # a perfect detector reports what the devkit keeps as GT
            attr = nusc.get("attribute", a["attribute_tokens"][0])["name"] if a["attribute_tokens"] else ""
            velocity = nusc.box_velocity(token)[:2]
            boxes.append({"sample_token": sample["token"], "translation": a["translation"], "size": a["size"],
                          "rotation": a["rotation"], "velocity": [float(v) for v in np.nan_to_num(velocity)],
                          "detection_name": name, "detection_score": 1.0, "attribute_name": attr})
        results[sample["token"]] = boxes
    meta = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": results}))


def test_detection_eval_of_ground_truth_gives_map_one(nusc, tmp_path):
    _gt_as_results(nusc, list(nus_splits.mini_val), tmp_path / "results.json")
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(tmp_path / "results.json"),
                       eval_set="mini_val", output_dir=str(tmp_path), verbose=False)
    metrics, _ = ev.evaluate()
    assert metrics.mean_ap == pytest.approx(1.0)
    assert len(ev.gt_boxes.all) > 20


def test_more_than_ten_scenes_make_a_trainval_set_the_devkit_evaluates(tmp_path):
    root = synthetic.make_dataset(tmp_path / "tv", scenes=11, samples_per_scene=1, seed=2, image_size=(32, 56),
                                  objects_per_scene=12, lidar_hard_fraction=0.0, camera_hard_fraction=0.0)
    splits = json.loads((root / "splits.json").read_text())
    assert (splits["version"], len(splits["train"]), len(splits["val"])) == ("v1.0-trainval", 9, 2)
    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    _gt_as_results(nusc, splits["val"], tmp_path / "results.json")
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(tmp_path / "results.json"),
                       eval_set="val", output_dir=str(tmp_path), verbose=False)
    metrics, _ = ev.evaluate()
    present = {b.detection_name for b in ev.gt_boxes.all}
    assert len(present) >= 5
    assert all(metrics.get_label_ap(name, 2.0) == pytest.approx(1.0) for name in present)


def test_num_lidar_pts_counts_points_inside_boxes_in_sensor_frame(nusc, dataroot):
    checked = 0
    for sample in nusc.sample:
        path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        assert points.shape[0] > 10_000
        assert set(np.unique(points[:, 4])) <= set(range(32)) and points[:, 3].max() <= 255
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            assert int(points_in_box(box, points[:, :3].T).sum()) == ann["num_lidar_pts"]
            checked += 1
    assert checked > 50


def _global_points(nusc, dataroot, sd_token) -> np.ndarray:
    """A scan's ``(N, 3)`` points in the global frame, through its calibration and ego pose."""
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    pts = np.fromfile(dataroot / sd["filename"], dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
    pts = pts @ Quaternion(cs["rotation"]).rotation_matrix.T + cs["translation"]
    return pts @ Quaternion(ego["rotation"]).rotation_matrix.T + ego["translation"]


def test_sweeps_see_objects_move_with_their_velocity(nusc, dataroot):
    """Points of a moving object, 5 sweeps (0.25 s) before a keyframe, sit ``v * 0.25 s`` behind."""
    errors = []
    for sample in nusc.sample:
        key = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        sweep = key
        for _ in range(5):
            sweep = nusc.get("sample_data", sweep["prev"])
        dt = (key["timestamp"] - sweep["timestamp"]) * 1e-6
        key_pts, sweep_pts = _global_points(nusc, dataroot, key["token"]), _global_points(nusc, dataroot, sweep["token"])
        for token in sample["anns"]:
            v = nusc.box_velocity(token)[:2]
            speed = float(np.linalg.norm(v))
            if not np.isfinite(speed) or speed < 2.0:
                continue
            box = nusc.get_box(token)
            heading = v / speed
            # A region covering both positions: the box stretched backwards along the motion,
            # its bottom raised 0.15 m above the ground.
            region = nusc.get_box(token)
            region.wlh = box.wlh + np.array([0.6, speed * dt + 0.6, 0.0])
            region.center = box.center - np.r_[heading * speed * dt / 2, -0.15]
            a = key_pts[points_in_box(region, key_pts.T)]
            b = sweep_pts[points_in_box(region, sweep_pts.T)]
            if len(a) >= 15 and len(b) >= 8:
                errors.append(float((a[:, :2].mean(0) - b[:, :2].mean(0)) @ heading) - speed * dt)
    assert len(errors) >= 3
    assert np.median(np.abs(errors)) < 0.3


def test_same_arguments_give_same_bytes(tmp_path):
    small = dict(scenes=2, samples_per_scene=1, seed=5, image_size=(48, 88), objects_per_scene=16)
    first = synthetic.make_dataset(tmp_path / "a", **small)
    again = synthetic.make_dataset(tmp_path / "b", **small)
    assert _digest(again) == _digest(first)
    other = synthetic.make_dataset(tmp_path / "c", **{**small, "seed": 6})
    table = Path("v1.0-mini") / "sample_annotation.json"
    assert (other / table).read_bytes() != (first / table).read_bytes()


def test_scene_names_follow_the_devkit_splits():
    version, names, record = tb.scene_names(6)
    assert version == "v1.0-mini" and record["val"] == list(nus_splits.mini_val) and len(record["train"]) == 4
    assert tb.scene_names(1)[2]["val"] == []
    version, names, record = tb.scene_names(20)
    assert version == "v1.0-trainval" and (record["train_split"], record["val_split"]) == ("train", "val")
    assert len(record["val"]) == 3 and set(record["val"]) <= set(nus_splits.val)
    assert set(record["train"]) <= set(nus_splits.train) and names == record["train"] + record["val"]


def test_visibility_levels_bin_the_visible_fraction():
    projected = np.array([0, 10, 10, 10, 10, 10, 10])
    visible = np.array([0, 0, 4, 5, 6, 8, 10])
    assert synthetic.visibility_level(projected, visible).tolist() == [1, 1, 2, 2, 3, 4, 4]


def test_hard_fractions_are_exact_per_scene():
    rng = np.random.default_rng(0)
    scene = sc.generate_scene(rng, 4.95, 40, 0.25, 0.15)
    n = len(scene.objects.hardness)
    assert n >= 36  # a few may find no room
    placed = scene.objects.hardness
    assert abs(placed.count("lidar_hard") - 10) <= 40 - n and placed.count("lidar_hard") <= 10
    assert abs(placed.count("camera_hard") - 6) <= 40 - n and placed.count("camera_hard") <= 6
    kinds = {k for k, h in zip(scene.objects.hard_kind, placed) if h == "lidar_hard"}
    assert kinds <= {"distant", "small", "dark"}


def _annotations(nusc):
    out = []
    for a in nusc.sample_annotation:
        sample = nusc.get("sample", a["sample_token"])
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        a = dict(a, dist=float(np.linalg.norm(np.array(a["translation"][:2]) - ego["translation"][:2])))
        out.append(a)
    return out


@pytest.fixture(scope="module")
def hard_nusc(tmp_path_factory) -> NuScenes:
    root = synthetic.make_dataset(tmp_path_factory.mktemp("hard") / "ds", scenes=2, samples_per_scene=2, seed=11,
                                  image_size=(96, 176), lidar_hard_fraction=0.3, camera_hard_fraction=0.3)
    return NuScenes("v1.0-mini", str(root), verbose=False)


def test_lidar_hard_objects_have_fewer_points_at_similar_range(hard_nusc):
    anns = [a for a in _annotations(hard_nusc) if 8.0 < a["dist"] < 30.0]
    easy = [a["num_lidar_pts"] for a in anns if a["dgfusion_hardness"] == "easy"]
    hard = [a["num_lidar_pts"] for a in anns if a["dgfusion_hard_kind"] in ("dark", "small")]
    assert len(easy) >= 10 and len(hard) >= 5
    assert np.median(hard) < 0.35 * np.median(easy)
    dark = [a["num_lidar_pts"] for a in anns if a["dgfusion_hard_kind"] == "dark"]
    assert dark and np.mean(dark) < 0.25 * np.mean(easy)


def test_camera_hard_objects_are_dim_or_occluded_but_dense(hard_nusc):
    anns = [a for a in _annotations(hard_nusc) if 5.0 < a["dist"] < 35.0]
    by = {h: [a for a in anns if a["dgfusion_hardness"] == h] for h in ("easy", "camera_hard")}
    occluded = [int(a["visibility_token"]) for a in anns if a["dgfusion_hard_kind"] == "occluded"]
    easy_vis = [int(a["visibility_token"]) for a in by["easy"]]
    if occluded:
        assert np.mean(occluded) < np.mean(easy_vis)
    # Camera-hard objects keep their points: no fewer than easy ones per square metre of face at range.
    density = {h: np.median([a["num_lidar_pts"] * a["dist"] ** 2 / (a["size"][1] * a["size"][2]) for a in v])
               for h, v in by.items()}
    assert density["camera_hard"] > 0.5 * density["easy"]
    # Dim objects: the pixel at the projected centre is close to the road colour.
    contrast = {h: _centre_contrast(hard_nusc, v) for h, v in (("easy", by["easy"]),
                                                               ("dim", [a for a in anns if a["dgfusion_hard_kind"] == "dim"]))}
    assert np.median(contrast["dim"]) < 0.5 * np.median(contrast["easy"])


def _centre_contrast(nusc, anns) -> list[float]:
    """|RGB at the projected box centre - road colour| over the camera that sees the centre."""
    road = np.array(sc.BACKGROUND_RGB, float)
    out = []
    for a in anns:
        sample = nusc.get("sample", a["sample_token"])
        for ch in synthetic.CAMERA_NAMES:
            path, boxes, k = nusc.get_sample_data(sample["data"][ch], selected_anntokens=[a["token"]])
            if not boxes or boxes[0].center[2] < 1.0:
                continue
            u, v = view_points(boxes[0].center[:, None], np.array(k), normalize=True)[:2, 0]
            img = np.asarray(Image.open(path))
            if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                out.append(float(np.abs(img[int(v), int(u)].astype(float) - road).mean()))
                break
    return out


def test_images_show_objects_at_projected_positions(nusc):
    hits = total = 0
    for a in nusc.sample_annotation:
        if a["dgfusion_hardness"] != "easy" or a["visibility_token"] != "4":
            continue
        sample = nusc.get("sample", a["sample_token"])
        for ch in synthetic.CAMERA_NAMES:
            path, boxes, k = nusc.get_sample_data(sample["data"][ch], selected_anntokens=[a["token"]])
            if not boxes or boxes[0].center[2] < 1.0:
                continue
            corners = view_points(boxes[0].corners(), np.array(k), normalize=True)[:2]
            img = np.asarray(Image.open(path)).astype(float)
            u0, v0 = np.floor(corners.min(1)).astype(int)
            u1, v1 = np.ceil(corners.max(1)).astype(int)
            if u0 < 2 or v0 < 2 or u1 > img.shape[1] - 3 or v1 > img.shape[0] - 3 or u1 - u0 < 6:
                continue
            uc, vc = view_points(boxes[0].center[:, None], np.array(k), normalize=True)[:2, 0].astype(int)
            ring = np.concatenate([img[v0 - 2, u0:u1], img[v1 + 2, u0:u1], img[v0:v1, u0 - 2], img[v0:v1, u1 + 2]])
            total += 1
            hits += np.abs(img[vc, uc] - np.median(ring, axis=0)).mean() > 20.0
            break
    assert total >= 10 and hits >= 0.8 * total


def test_cli_writes_a_dataset_and_rejects_bad_input(tmp_path):
    out = tmp_path / "cli"
    rc = cli.main(["make-dataset", str(out), "--scenes", "1", "--samples-per-scene", "1", "--image-size", "32", "48",
                   "--objects-per-scene", "12", "--quiet"])
    assert rc == 0 and (out / "v1.0-mini" / "sample.json").is_file()
    assert len(list((out / "sweeps" / "LIDAR_TOP").iterdir())) == 9
    img = Image.open(next((out / "samples" / "CAM_FRONT").iterdir()))
    assert img.size == (48, 32)
    with pytest.raises(ValueError, match="not empty"):
        synthetic.make_dataset(out, scenes=1, samples_per_scene=1)
    synthetic.make_dataset(out, scenes=1, samples_per_scene=1, image_size=(32, 48), objects_per_scene=12,
                           overwrite=True)
    for kwargs, match in (({"scenes": 0}, "scenes"), ({"samples_per_scene": -1}, "samples_per_scene"),
                          ({"lidar_hard_fraction": 1.5}, "lidar_hard_fraction"),
                          ({"lidar_hard_fraction": 0.6, "camera_hard_fraction": 0.6}, "exceed"),
                          ({"image_size": (0, 10)}, "image_size")):
        with pytest.raises(ValueError, match=match):
            synthetic.make_dataset(tmp_path / "bad", **kwargs)
    with pytest.raises(TypeError, match="scenes"):
        synthetic.make_dataset(tmp_path / "bad", scenes=2.5)
    with pytest.raises(TypeError, match="camera_hard_fraction"):
        synthetic.make_dataset(tmp_path / "bad", camera_hard_fraction="0.2")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        synthetic.make_dataset(blocker)
    with pytest.raises(ValueError, match="not writable"):
        synthetic.make_dataset(blocker / "sub")
