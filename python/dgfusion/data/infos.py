"""Info records: one plain dict per keyframe, read once from a nuScenes root and reused.

``dgfusion create-infos --data-root D --version V --split S --out F`` writes them;
:func:`load_infos` reads them back (and also reads mmdetection3d v1.x and legacy
info files, see :mod:`dgfusion.data.readers`, which return the same records).

Record schema (every reader returns exactly these keys; ``M`` = number of boxes)
---------------------------------------------------------------------------------
``token``            str, the sample token.
``scene_name``       str (``""`` when the source does not say).
``timestamp``        float, keyframe LiDAR time in seconds.
``lidar_token``      str, LIDAR_TOP sample_data token (``""`` when unknown).
``lidar_path``       str, path of the keyframe ``.pcd.bin`` relative to the data root
                     (float32 x5: x, y, z, intensity, ring).
``lidar2ego``        (4, 4) float64, LiDAR -> ego at the keyframe.
``ego2global``       (4, 4) float64, ego -> global at the keyframe LiDAR time.
``sweeps``           list, most recent first, of dicts: ``path`` (relative),
                     ``sensor2lidar`` (4, 4) float64 (sweep LiDAR frame -> keyframe
                     LiDAR frame, through the global frame), ``time_lag`` float seconds
                     (keyframe time - sweep time, >= 0). Up to ``max_sweeps`` (10) earlier
                     LIDAR_TOP frames (keyframes and intermediate sweeps alike).
``cams``             dict ``{CAM_NAME: {...}}`` for the cameras present among
                     :data:`dgfusion.conventions.CAMERA_NAMES`: ``path`` (relative),
                     ``intrinsics`` (3, 3) float64, ``camera2lidar`` (4, 4) float64
                     (camera -> keyframe LiDAR, through the global frame, so ego motion
                     between the camera and LiDAR times is compensated as in BEVFusion),
                     ``lidar2image`` (4, 4) float64 ``= K_4x4 @ inv(camera2lidar)``
                     (homogeneous ``(u d, v d, d, 1)``), ``timestamp`` float seconds,
                     ``sample_data_token`` str.
``gt_boxes``         (M, 9) float32 ``(x, y, z, dx, dy, dz, yaw, vx, vy)`` in the keyframe
                     LiDAR frame: z at the box centre, ``dx`` = nuScenes length (along the
                     heading), ``dy`` = width, yaw CCW from +x wrapped to [-pi, pi),
                     velocity (m/s) rotated into the LiDAR frame; a velocity the source
                     cannot estimate (a single annotation, NaN in the devkit) is stored as 0
                     with ``velocity_valid`` False.
``velocity_valid``   (M,) bool.
``gt_labels``        (M,) int64, index into :data:`~dgfusion.conventions.CLASS_NAMES`,
                     -1 for a category outside the 10 detection classes.
``gt_names``         list[str] (M): the detection class name, else the source's
                     category name (``"other"`` when the source only says "not one of
                     the 10").
``num_lidar_pts``    (M,) int64 (-1 when the source does not know).
``num_radar_pts``    (M,) int64 (-1 when unknown).
``valid_flag``       (M,) bool: ``num_lidar_pts + num_radar_pts > 0`` (mmdetection3d's
                     ``valid_flag``; taken from the file when it has one).
``visibility``       (M,) int64, the nuScenes visibility level 1-4 (0-40 %, 40-60 %,
                     60-80 %, 80-100 %), 0 when unknown.
``attributes``       list[str] (M): the annotation's attribute names joined by ``","``
                     (``""`` when none).
``instance_tokens``  list[str] (M) (``""`` when unknown).
``ann_tokens``       list[str] (M), sample_annotation tokens (``""`` when unknown).
``hardness``         list[str] (M): ``"lidar_hard"``, ``"camera_hard"`` or ``"easy"`` from
                     the synthetic generator's ``dgfusion_hardness`` field, else
                     ``"unknown"``.

Every array is numpy; a record pickles as is. Files written here are a pickle of
``{"metadata": {"format": "dgfusion-infos", "schema": 1, "version", "split",
"data_root_name"}, "infos": [record, ...]}`` holding numpy arrays and plain values only,
written atomically; every info file is read through the data-only unpickler of
:mod:`dgfusion.fileio`, so a file that names any other global is refused, never run
(caches written before that rule have the same layout and read the same way).

Splits: ``all`` (every scene of the version); when the data root holds the
synthetic generator's ``splits.json`` (``{"train": [scene names], "val": [...],
"train_split": "mini_train", "val_split": "mini_val", ...}``), its scene lists (by
key or by the devkit split name it records); otherwise ``train``/``val``/``test``/
``mini_train``/``mini_val``/... from ``nuscenes.utils.splits`` (for ``v1.0-mini``,
``train``/``val`` mean the mini splits, as mmdetection3d does).
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from dgfusion.conventions import CAMERA_NAMES, CLASS_NAMES, CLASS_TO_LABEL
from dgfusion.data.tables import check_loaded_tables, check_table_files
from dgfusion.fileio import ForbiddenGlobalError, atomic_write, load_data_pickle

INFO_FORMAT = "dgfusion-infos"
INFO_SCHEMA = 1
LIDAR_CHANNEL = "LIDAR_TOP"
HARDNESS_VALUES = ("lidar_hard", "camera_hard", "easy", "unknown")
SPLIT_FILE = "splits.json"  # written by dgfusion.data.synthetic

RECORD_KEYS = (
    "token", "scene_name", "timestamp", "lidar_token", "lidar_path", "lidar2ego", "ego2global",
    "sweeps", "cams", "gt_boxes", "velocity_valid", "gt_labels", "gt_names", "num_lidar_pts",
    "num_radar_pts", "valid_flag", "visibility", "attributes", "instance_tokens", "ann_tokens",
    "hardness",
)  # fmt: skip


# ----------------------------------------------------------------------------- geometry


def pose_matrix(translation, rotation_wxyz) -> np.ndarray:
    """``(3,)`` translation and ``(4,)`` quaternion ``(w, x, y, z)`` -> ``(4, 4)`` float64."""
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(np.asarray(rotation_wxyz, dtype=np.float64)).rotation_matrix
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def wrap_angle(angle):
    """Wraps radians to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def pad_intrinsics(intrinsics) -> np.ndarray:
    """``(3, 3)`` camera matrix -> ``(4, 4)`` float64 with ``[3, 3] = 1``."""
    k = np.eye(4)
    k[:3, :3] = np.asarray(intrinsics, dtype=np.float64)
    return k


def lidar_to_image(intrinsics, camera2lidar) -> np.ndarray:
    """``K_4x4 @ inv(camera2lidar)``: LiDAR ``(x, y, z, 1)`` -> ``(u d, v d, d, 1)``."""
    return pad_intrinsics(intrinsics) @ np.linalg.inv(np.asarray(camera2lidar, dtype=np.float64))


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


# ----------------------------------------------------------------------------- devkit


def _get(nusc, table: str, token: str, referrer: str) -> dict:
    """``nusc.get`` with an error that names the missing token and who referenced it."""
    try:
        return nusc.get(table, token)
    except KeyError:
        raise ValueError(f"nuScenes table '{table}' has no token {token!r} (referenced by {referrer})") from None


def open_nuscenes(data_root: str | Path, version: str):
    """``NuScenes(version, data_root)`` with clear errors for a missing, malformed or inconsistent root."""
    from nuscenes.nuscenes import NuScenes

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


def find_split_file(data_root: str | Path) -> Path | None:
    """The synthetic generator's split file in ``data_root``, if any."""
    path = Path(data_root) / SPLIT_FILE
    return path if path.is_file() else None


def split_scenes(data_root: str | Path, version: str, split: str, all_scene_names: list[str]) -> list[str]:
    """Scene names of ``split`` (see the module docstring for the rules)."""
    if split == "all":
        return list(all_scene_names)
    split_file = find_split_file(data_root)
    if split_file is not None:
        try:
            table = json.loads(split_file.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"split file {split_file} is not valid JSON: {exc}") from None
        if isinstance(table, dict):  # the devkit names of the file's splits ("mini_val") work too
            aliases = {table.get("train_split"): "train", table.get("val_split"): "val"}
            split = split if split in table else aliases.get(split, split)
        if not isinstance(table, dict) or not isinstance(table.get(split), list):
            keys = sorted(k for k, v in table.items() if isinstance(v, list)) if isinstance(table, dict) else []
            raise ValueError(f"split: {split!r} is not in split file {split_file} (has {keys})")
        return list(table[split])
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes()
    if version.endswith("mini") and split in ("train", "val"):
        split = f"mini_{split}"
    if split not in scenes:
        raise ValueError(f"split: unknown split {split!r}; expected one of {sorted(scenes) + ['all']}")
    return scenes[split]


def create_infos(
    data_root: str | Path,
    version: str,
    split: str = "train",
    out_path: str | Path | None = None,
    max_sweeps: int = 10,
    check_files: bool = True,
) -> list[dict[str, Any]]:
    """Reads a nuScenes root with the devkit and returns (and optionally writes) info records.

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
    if out_path is not None:
        save_infos(infos, out_path, {"version": version, "split": split, "data_root_name": Path(data_root).name})
    return infos


def sample_info(
    nusc, sample: dict, scene_name: str, max_sweeps: int = 10, check_root: Path | None = None
) -> dict[str, Any]:
    """One info record (schema in the module docstring) for a devkit ``sample`` record.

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


# ----------------------------------------------------------------------------- files


PER_BOX_KEYS = ("gt_labels", "gt_names", "num_lidar_pts", "num_radar_pts", "valid_flag", "visibility", "attributes",
                "instance_tokens", "ann_tokens", "hardness", "velocity_valid")  # fmt: skip


def validate_record(record: Any, where: str = "info record") -> None:
    """Checks one record against the schema above; ``ValueError`` naming the sample and field.

    Poses and calibrations must be finite (rotations invertible), sweep time lags finite
    and ``>= 0``, boxes finite with positive sizes, labels in ``-1 .. 9``: a bad value is
    refused where it is read, not found later as NaN points or a missing sweep.
    """
    if not isinstance(record, dict):
        raise ValueError(f"{where}: expected a dict record, got a {type(record).__name__}")
    missing = [k for k in RECORD_KEYS if k not in record]
    if missing:
        raise ValueError(f"{where}: missing fields {missing}")
    where = f"{where} (sample {record['token']})"
    for key in ("token", "lidar_path"):
        if not isinstance(record[key], str):
            raise ValueError(f"{where}: {key} must be a string, got {record[key]!r}")
    _finite_number(record["timestamp"], f"{where}: timestamp")
    for key in ("lidar2ego", "ego2global"):
        check_matrix(record[key], (4, 4), f"{where}: {key}", rigid=True)
    if not isinstance(record["sweeps"], list):
        raise ValueError(f"{where}: sweeps must be a list, got a {type(record['sweeps']).__name__}")
    for i, sweep in enumerate(record["sweeps"]):
        _check_fields(sweep, ("path", "sensor2lidar", "time_lag"), f"{where}: sweeps[{i}]")
        _finite_number(sweep["time_lag"], f"{where}: sweeps[{i}]: time_lag")
        if sweep["time_lag"] < 0:
            raise ValueError(f"{where}: sweeps[{i}]: time_lag {sweep['time_lag']} is negative (a sweep after its keyframe)")
    _check_matrices(record["sweeps"], "sensor2lidar", (4, 4), lambda i: f"{where}: sweeps[{i}]", rigid=True)
    if not isinstance(record["cams"], dict):
        raise ValueError(f"{where}: cams must be a dict, got a {type(record['cams']).__name__}")
    names, cams = list(record["cams"]), list(record["cams"].values())
    for name, cam in zip(names, cams):
        _check_fields(cam, ("path", "intrinsics", "camera2lidar", "lidar2image"), f"{where}: cams[{name!r}]")
    for field, shape, rigid in (("intrinsics", (3, 3), True), ("camera2lidar", (4, 4), True), ("lidar2image", (4, 4), False)):
        _check_matrices(cams, field, shape, lambda i: f"{where}: cams[{names[i]!r}]", rigid)
    _check_boxes(record, where)


#: A rotation block whose determinant is below this (in magnitude) is singular.
MIN_ROTATION_DET = 1e-6


def check_matrix(value: Any, shape: tuple[int, int], what: str, rigid: bool = False) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``; ``rigid``: its rotation block is invertible."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a {shape[0]}x{shape[1]} matrix of numbers, got {value!r}") from None
    if m.shape != shape:
        raise ValueError(f"{what} must be a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{what} has non-finite values")
    if rigid and abs(np.linalg.det(m[:3, :3])) < MIN_ROTATION_DET:
        raise ValueError(f"{what} has a singular rotation (determinant {np.linalg.det(m[:3, :3]):.3g})")
    return m


def _finite_number(value: Any, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")


def _check_fields(item: Any, fields: tuple[str, ...], where: str) -> None:
    """``item`` is a dict with ``fields``, the first of them (``path``) a string."""
    lacks = [f for f in fields if not isinstance(item, dict) or f not in item]
    if lacks:
        raise ValueError(f"{where}: expected a dict with {list(fields)}, missing {lacks}")
    if not isinstance(item[fields[0]], str):
        raise ValueError(f"{where}: {fields[0]} must be a string, got {item[fields[0]]!r}")


def _check_matrices(items: list[dict], field: str, shape: tuple[int, int], where_of, rigid: bool) -> None:
    """:func:`check_matrix` of ``item[field]`` for every item, in one vectorised pass when all
    are fine (a record has up to 16 of them); else the first bad one is named."""
    try:
        stack = np.asarray([item[field] for item in items], dtype=np.float64)
        ok = stack.shape == (len(items), *shape) and bool(np.isfinite(stack).all())
        ok = ok and (not rigid or bool((np.abs(np.linalg.det(stack[:, :3, :3])) >= MIN_ROTATION_DET).all()))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        for i, item in enumerate(items):
            check_matrix(item[field], shape, f"{where_of(i)}: {field}", rigid)


def _check_boxes(record: dict, where: str) -> None:
    boxes = np.asarray(record["gt_boxes"])
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f"{where}: gt_boxes has shape {boxes.shape}, expected (M, 9)")
    m = boxes.shape[0]
    for key in PER_BOX_KEYS:
        n = len(record[key]) if hasattr(record[key], "__len__") else None
        if n != m:
            raise ValueError(f"{where}: {key} has {n if n is not None else 'no'} entries for {m} boxes")
    bad = np.flatnonzero(~np.all(np.isfinite(boxes[:, :7]), axis=1) | np.any(boxes[:, 3:6] <= 0, axis=1))
    if bad.size:
        raise ValueError(f"{where}: box {int(bad[0])} has a non-positive or non-finite size or centre: {boxes[bad[0], :7]}")
    bad = np.flatnonzero(~np.all(np.isfinite(boxes[:, 7:9]), axis=1))
    if bad.size:
        raise ValueError(
            f"{where}: box {int(bad[0])} has a non-finite velocity {boxes[bad[0], 7:9]} (store an unknown one as 0 with velocity_valid False)"
        )
    labels = np.asarray(record["gt_labels"])
    if m and (labels.dtype.kind not in "iu" or labels.min() < -1 or labels.max() >= len(CLASS_NAMES)):
        raise ValueError(f"{where}: gt_labels must be integers in -1..{len(CLASS_NAMES) - 1}, got {labels[:10].tolist()}")


def save_infos(infos: list[dict], out_path: str | Path, metadata: dict | None = None) -> Path:
    """Writes records as a dgfusion info pickle, atomically (:func:`dgfusion.fileio.atomic_write`);
    returns the path.

    What is written must read back through the data-only unpickler: a record field holding
    any other object is a ``ValueError`` naming the object's global, and nothing is written.
    """
    for i, record in enumerate(infos):
        validate_record(record, f"infos[{i}]")
    out = Path(out_path)
    meta = {"format": INFO_FORMAT, "schema": INFO_SCHEMA, "class_names": CLASS_NAMES, **(metadata or {})}
    data = pickle.dumps({"metadata": meta, "infos": infos}, protocol=pickle.HIGHEST_PROTOCOL)
    try:
        load_data_pickle(data)
    except ForbiddenGlobalError as exc:
        raise ValueError(f"infos: not written to {out}: {exc}; records hold numpy arrays and plain values only") from None
    return atomic_write(out, lambda f: f.write(data))


def load_infos(path: str | Path) -> list[dict[str, Any]]:
    """Reads an info file: ours, mmdetection3d v1.x (``data_list``), legacy (``infos``) or
    OpenPCDet's (a plain list).

    The file is read once, through the data-only unpickler
    (:func:`dgfusion.data.readers.read_pickle`). Raises ``FileNotFoundError`` for a
    missing file and ``ValueError`` naming the file when it is not a pickle, names a
    global that is not data, or has none of the known layouts.
    """
    from dgfusion.data import readers

    content = readers.read_pickle(path)
    if isinstance(content, dict) and "data_list" in content:
        return readers.mmdet3d_records(content, path)
    if isinstance(content, list):
        return readers.openpcdet_records(content, path)
    if isinstance(content, dict) and isinstance(content.get("infos"), list):
        if content.get("metadata", {}).get("format") != INFO_FORMAT:
            return readers.legacy_records(content, path)
        schema = content["metadata"].get("schema")
        if schema != INFO_SCHEMA:
            raise ValueError(f"info file {path}: schema {schema}, this dgfusion reads schema {INFO_SCHEMA}")
        for i, record in enumerate(content["infos"]):
            validate_record(record, f"info file {path}, infos[{i}]")
        return content["infos"]
    kind = type(content).__name__ + (f" with keys {sorted(content)[:8]}" if isinstance(content, dict) else "")
    raise ValueError(f"info file {path}: expected a dict with 'infos' or 'data_list', or a list, got a {kind}")
