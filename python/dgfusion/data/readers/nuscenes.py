"""nuScenes tables read through the devkit: one info record per keyframe.

:func:`open_nuscenes` is the one place that builds the devkit's ``NuScenes`` object
(info creation and the evaluation both use it); :func:`read_nuscenes` turns the
keyframes of a split (rules in :mod:`dgfusion.data.nuscenes_splits`) into records
(schema in :mod:`dgfusion.data.records`) and validates them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from dgfusion.conventions import CAMERA_NAMES, CLASS_TO_LABEL
from dgfusion.data.geometry import lidar_to_image, pose_matrix, wrap_angle
from dgfusion.data.nuscenes_splits import find_version, split_scenes
from dgfusion.data.records import HARDNESS_VALUES, validate_records
from dgfusion.data.tables import check_loaded_tables, check_table_files

LIDAR_CHANNEL = "LIDAR_TOP"


def detection_label(category_name: str) -> tuple[int, str]:
    """A nuScenes (or Lyft-style short) category name -> ``(label, gt_name)``.

    nuScenes names map through the devkit's ``category_to_detection_name``; a name that
    already is one of the 10 classes (Lyft: ``car``, ``truck``, ...) keeps it; anything
    else is ``-1`` with the category name kept.
    """
    from nuscenes.eval.detection.utils import category_to_detection_name

    name = category_to_detection_name(category_name) or (category_name if category_name in CLASS_TO_LABEL else None)
    if name is None:
        return -1, category_name
    return CLASS_TO_LABEL[name], name


def _get(nusc, table: str, token: str, referrer: str) -> dict:
    """``nusc.get`` with an error that names the missing token and who referenced it."""
    try:
        return nusc.get(table, token)
    except KeyError:
        raise ValueError(f"nuScenes table '{table}' has no token {token!r} (referenced by {referrer})") from None


def open_nuscenes(data_root: str | Path, version: str | None = None):
    """The devkit's ``NuScenes(version, data_root)``, quietly (``version``: the one found in
    ``data_root`` when not given), with clear errors for a missing, malformed or inconsistent root."""
    from nuscenes.nuscenes import NuScenes

    version = version or find_version(data_root)
    table_dir = Path(data_root) / version
    if not table_dir.is_dir():
        raise FileNotFoundError(f"data_root: no table folder {table_dir} (version {version!r})")
    try:
        nusc = NuScenes(version=version, dataroot=str(data_root), verbose=False)
    except AssertionError as exc:  # the devkit asserts on missing table files
        raise ValueError(f"nuScenes tables in {table_dir}: {exc}") from None
    except (KeyError, TypeError, AttributeError, IndexError, ValueError) as exc:
        check_table_files(table_dir)  # names the malformed file, record and field, if one is
        if isinstance(exc, KeyError):
            raise ValueError(f"nuScenes tables in {table_dir} reference a token that does not exist: {exc.args[0]!r}") from None
        raise ValueError(f"nuScenes tables in {table_dir} could not be read: {exc}") from None
    check_loaded_tables(nusc, table_dir)
    return nusc


def read_nuscenes(
    data_root: str | Path, version: str, split: str = "train", max_sweeps: int = 10, check_files: bool = True
) -> list[dict[str, Any]]:
    """Reads a nuScenes root with the devkit: the validated info records of ``split``.

    One record per keyframe of the split's scenes, scenes in table order and samples in
    time order (read from the sample table, so truncated tables whose scene links
    dangle still give their samples). ``check_files``: every referenced sensor file
    must exist (else ``FileNotFoundError`` naming the first missing one).
    """
    if max_sweeps < 0:
        raise ValueError(f"max_sweeps: expected >= 0, got {max_sweeps}")
    nusc = open_nuscenes(data_root, version)
    wanted = set(split_scenes(data_root, version, split, [s["name"] for s in nusc.scene]))
    scene_tokens = {s["token"] for s in nusc.scene}
    orphan = next((s for s in nusc.sample if s["scene_token"] not in scene_tokens), None)
    if orphan is not None:
        raise ValueError(f"nuScenes table 'scene' has no token {orphan['scene_token']!r} (referenced by sample {orphan['token']})")
    scene_order = {s["token"]: (i, s["name"]) for i, s in enumerate(nusc.scene) if s["name"] in wanted}
    samples = sorted(
        (s for s in nusc.sample if s["scene_token"] in scene_order),
        key=lambda s: (scene_order[s["scene_token"]][0], s["timestamp"]),
    )
    check_root = Path(data_root) if check_files else None
    infos = [sample_info(nusc, s, scene_order[s["scene_token"]][1], max_sweeps, check_root) for s in samples]
    if not infos:
        raise ValueError(f"split {split!r} of {version} in {data_root} has no samples (wanted scenes: {sorted(wanted)})")
    return validate_records(infos)


def sample_info(
    nusc, sample: dict, scene_name: str, max_sweeps: int = 10, check_root: Path | None = None
) -> dict[str, Any]:
    """One info record (schema in :mod:`dgfusion.data.records`) for a devkit ``sample`` record.

    ``check_root``: when given, each sensor file must exist under it (checked as it is
    met, the keyframe LiDAR scan first).
    """
    where = f"sample {sample['token']}"

    def checked(sd: dict) -> str:
        if check_root is not None and not (check_root / sd["filename"]).is_file():
            raise FileNotFoundError(
                f"sensor file {check_root / sd['filename']} ({where}, sample_data {sd['token']}) does not exist "
                "(check_files=False / --no-check-files writes the infos anyway)"
            )
        return sd["filename"]

    if LIDAR_CHANNEL not in sample["data"]:
        raise ValueError(f"{where} has no {LIDAR_CHANNEL} sample_data")
    lidar_sd = _get(nusc, "sample_data", sample["data"][LIDAR_CHANNEL], where)
    lidar_path = checked(lidar_sd)
    lidar2ego, ego2global = _sensor_poses(nusc, lidar_sd)
    global2lidar = np.linalg.inv(ego2global @ lidar2ego)
    key_time = lidar_sd["timestamp"] * 1e-6

    sweeps = []
    prev = lidar_sd["prev"]
    while prev and len(sweeps) < max_sweeps:
        sd = _get(nusc, "sample_data", prev, f"sample_data {lidar_sd['token']} field 'prev'")
        l2e, e2g = _sensor_poses(nusc, sd)
        sweeps.append(
            {"path": checked(sd), "sensor2lidar": global2lidar @ e2g @ l2e, "time_lag": key_time - sd["timestamp"] * 1e-6}
        )
        lidar_sd, prev = sd, sd["prev"]

    cams = {}
    for name in CAMERA_NAMES:
        if name not in sample["data"]:
            continue
        sd = _get(nusc, "sample_data", sample["data"][name], where)
        c2e, e2g = _sensor_poses(nusc, sd)
        camera2lidar = global2lidar @ e2g @ c2e
        intrinsics = np.asarray(_get(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], where)["camera_intrinsic"])
        if intrinsics.shape != (3, 3):
            raise ValueError(f"sample_data {sd['token']} ({name}): camera_intrinsic has shape {intrinsics.shape}, expected (3, 3)")
        cams[name] = {
            "path": checked(sd),
            "intrinsics": intrinsics.astype(np.float64),
            "camera2lidar": camera2lidar,
            "lidar2image": lidar_to_image(intrinsics, camera2lidar),
            "timestamp": sd["timestamp"] * 1e-6,
            "sample_data_token": sd["token"],
        }

    anns = [_get(nusc, "sample_annotation", t, where) for t in sample["anns"]]
    record = {
        "token": sample["token"],
        "scene_name": scene_name,
        "timestamp": key_time,
        "lidar_token": sample["data"][LIDAR_CHANNEL],
        "lidar_path": lidar_path,
        "lidar2ego": lidar2ego,
        "ego2global": ego2global,
        "sweeps": sweeps,
        "cams": cams,
    }
    record.update(_annotation_fields(nusc, anns, global2lidar))
    return record


def _sensor_poses(nusc, sd: dict) -> tuple[np.ndarray, np.ndarray]:
    """(sensor2ego, ego2global) 4x4 of one sample_data record."""
    cs = _get(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
    pose = _get(nusc, "ego_pose", sd["ego_pose_token"], f"sample_data {sd['token']}")
    return pose_matrix(cs["translation"], cs["rotation"]), pose_matrix(pose["translation"], pose["rotation"])


def _annotation_fields(nusc, anns: list[dict], global2lidar: np.ndarray) -> dict[str, Any]:
    """The per-box fields of a record from devkit sample_annotation records."""
    m = len(anns)
    boxes = np.zeros((m, 9), dtype=np.float64)
    velocity_valid = np.zeros(m, dtype=bool)
    labels, names, attributes, visibility, hardness = [], [], [], [], []
    rot = global2lidar[:3, :3]
    for i, ann in enumerate(anns):
        where = f"sample_annotation {ann['token']}"
        size = np.asarray(ann["size"], dtype=np.float64)  # (w, l, h)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"{where}: box size {ann['size']} must be three positive numbers (w, l, h)")
        centre = global2lidar @ np.append(np.asarray(ann["translation"], dtype=np.float64), 1.0)
        heading = rot @ pose_matrix(np.zeros(3), ann["rotation"])[:3, 0]
        for ref in ("prev", "next"):  # box_velocity would raise a bare KeyError on a dangling link
            if ann[ref]:
                _get(nusc, "sample_annotation", ann[ref], f"{where} field '{ref}'")
        velocity = rot @ nusc.box_velocity(ann["token"])
        velocity_valid[i] = bool(np.all(np.isfinite(velocity[:2])))
        boxes[i, :3] = centre[:3]
        boxes[i, 3:6] = size[[1, 0, 2]]
        boxes[i, 6] = math.atan2(heading[1], heading[0])
        boxes[i, 7:9] = velocity[:2] if velocity_valid[i] else 0.0
        category = _get(nusc, "instance", ann["instance_token"], where)["category_token"]
        label, name = detection_label(_get(nusc, "category", category, f"instance {ann['instance_token']}")["name"])
        labels.append(label)
        names.append(name)
        attributes.append(",".join(_get(nusc, "attribute", t, where)["name"] for t in ann["attribute_tokens"]))
        vis = ann.get("visibility_token", "")
        visibility.append(int(_get(nusc, "visibility", vis, where)["token"]) if vis else 0)
        hard = ann.get("dgfusion_hardness", "unknown")
        if hard not in HARDNESS_VALUES:
            raise ValueError(f"{where}: dgfusion_hardness {hard!r} is not one of {HARDNESS_VALUES}")
        hardness.append(hard)
    boxes[:, 6] = wrap_angle(boxes[:, 6])
    num_lidar = np.array([a.get("num_lidar_pts", -1) for a in anns], dtype=np.int64)
    num_radar = np.array([a.get("num_radar_pts", -1) for a in anns], dtype=np.int64)
    return {
        "gt_boxes": boxes.astype(np.float32),
        "velocity_valid": velocity_valid,
        "gt_labels": np.array(labels, dtype=np.int64),
        "gt_names": names,
        "num_lidar_pts": num_lidar,
        "num_radar_pts": num_radar,
        "valid_flag": (np.maximum(num_lidar, 0) + np.maximum(num_radar, 0)) > 0,
        "visibility": np.array(visibility, dtype=np.int64),
        "attributes": attributes,
        "instance_tokens": [a["instance_token"] for a in anns],
        "ann_tokens": [a["token"] for a in anns],
        "hardness": hardness,
    }
