"""mmdetection3d v1.x info files: ``{"metainfo", "data_list"}``."""

from __future__ import annotations

import functools
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dgfusion.conventions import CAMERA_NAMES, CLASS_TO_LABEL
from dgfusion.data.geometry import lidar_to_image
from dgfusion.data.readers.common import box_rows, finish_record, read_each, read_pickle, relative_path, velocities
from dgfusion.data.readers.legacy import legacy_to_boxes
from dgfusion.data.records import check_matrix

# mmdetection3d's NuScenesDataset class order (label index -> name) when a file has no metainfo.
MMDET3D_NUSCENES_CLASSES = (
    "car", "truck", "trailer", "bus", "construction_vehicle",
    "bicycle", "motorcycle", "pedestrian", "traffic_cone", "barrier",
)  # fmt: skip
MMDET3D_NUSCENES_PREFIX: dict[str, str] = {
    "pts": "samples/LIDAR_TOP",
    "sweeps": "sweeps/LIDAR_TOP",
    **{cam: f"samples/{cam}" for cam in CAMERA_NAMES},
}
BoxOrder = Literal["auto", "lwh", "legacy"]
VEHICLE_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle")


def guess_box_order(boxes: np.ndarray, names: list[str], min_gap: float = 0.5) -> Literal["lwh", "legacy"]:
    """Which order the footprint sizes (columns 3-4) of ``(N, >=5)`` ``boxes`` are in.

    Vehicles are longer than wide, so among the boxes named one of
    :data:`VEHICLE_CLASSES` whose two footprint sides differ by more than ``min_gap``
    metres, a majority with column 3 > column 4 means ``(l, w)`` (mmdetection3d v1.x),
    otherwise ``(w, l)`` (the legacy SECOND numbers that some v1.x files still carry).
    A majority vote survives a few wrong labels; other classes are no evidence (a
    nuScenes barrier is wider than long). No vehicle at all: ``"lwh"``.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 5 or len(names) != boxes.shape[0]:
        raise ValueError(f"boxes: expected (N, >=5) with N names, got shape {boxes.shape} and {len(names)} names")
    gap = boxes[:, 3] - boxes[:, 4]
    evidence = np.isin(np.asarray(names, dtype=object), VEHICLE_CLASSES) & (np.abs(gap) > min_gap)
    if not evidence.any():
        return "lwh"
    return "lwh" if np.mean(gap[evidence] > 0) >= 0.5 else "legacy"


def read_mmdet3d_infos(
    path: str | Path, box_order: BoxOrder = "auto", data_prefix: dict[str, str] | None = None
) -> list[dict[str, Any]]:
    """Reads an mmdetection3d v1.x info pickle (``metainfo`` + ``data_list``).

    ``bbox_3d`` is ``[x, y, z, l, w, h, yaw]`` in the LiDAR frame, z at the box centre
    (mmdetection3d shifts to the bottom only when it builds its box objects);
    ``bbox_label_3d`` indexes the file's ``metainfo`` classes and is mapped to ours by
    name. ``box_order="auto"`` detects files that still hold the legacy SECOND numbers
    (see :func:`guess_box_order`) and warns when it converts them; ``"lwh"`` / ``"legacy"``
    force one reading. ``data_prefix`` maps ``pts`` / ``sweeps`` / camera names to the
    folders of bare file names.
    """
    if box_order not in ("auto", "lwh", "legacy"):
        raise ValueError(f"box_order: expected 'auto', 'lwh' or 'legacy', got {box_order!r}")
    return mmdet3d_records(read_pickle(path), path, box_order, data_prefix)


def mmdet3d_records(
    content: Any, path: str | Path, box_order: BoxOrder = "auto", data_prefix: dict[str, str] | None = None
) -> list[dict[str, Any]]:
    """:func:`read_mmdet3d_infos` of a file's unpickled ``content`` (``path`` names it in messages)."""
    if not isinstance(content, dict) or not isinstance(content.get("data_list"), list):
        raise ValueError(f"info file {path}: not an mmdetection3d v1.x file (no 'data_list' list)")
    prefix = data_prefix or {}
    id_to_name = _mmdet3d_classes(content.get("metainfo", {}) or {})
    raw, where = content["data_list"], f"info file {path}, data_list"
    all_boxes = read_each(raw, where, _mmdet3d_boxes)
    order = box_order
    if order == "auto":
        names = [id_to_name.get(_label_of(inst), "") for r in raw for inst in r.get("instances", [])]
        order = guess_box_order(np.concatenate(all_boxes) if all_boxes else np.zeros((0, 7)), names)
        if order == "legacy":
            warnings.warn(
                f"{path}: bbox_3d sizes are in (w, l) order, i.e. the legacy SECOND convention "
                "[x, y, z, w, l, h, -yaw - pi/2]; converting them (pass box_order='lwh' to read them as is)",
                stacklevel=3,
            )
    lidar2cam_fixed = _lidar2cam_translation_is_negated(raw)
    if lidar2cam_fixed:
        warnings.warn(
            f"{path}: lidar2cam translations are the negated camera positions (an old converter's bug: "
            "cam2ego disagrees with them); using camera2lidar = [R^T | -t]",
            stacklevel=3,
        )
    boxes = [legacy_to_boxes(b) if order == "legacy" else b for b in all_boxes]
    parse = functools.partial(_mmdet3d_record, id_to_name=id_to_name, prefix=prefix, lidar2cam_fixed=lidar2cam_fixed)
    return read_each(raw, where, parse, boxes)


def _labels_to_ours(labels, id_to_name: dict[int, str]) -> tuple[np.ndarray, list[str]]:
    ours, names = [], []
    for label in np.asarray(labels, dtype=np.int64).reshape(-1):
        name = id_to_name.get(int(label))
        ours.append(CLASS_TO_LABEL.get(name, -1) if name is not None else -1)
        names.append(name if name is not None else "other")
    return np.array(ours, dtype=np.int64), names


def _label_of(instance: dict) -> int:
    """An instance's 3D label (``bbox_label_3d``, else ``bbox_label``; -1 when neither)."""
    return int(instance.get("bbox_label_3d", instance.get("bbox_label", -1)))


def _mmdet3d_classes(metainfo: dict) -> dict[int, str]:
    if "categories" in metainfo:
        return {int(i): name for name, i in metainfo["categories"].items()}
    classes = metainfo.get("classes", metainfo.get("CLASSES", MMDET3D_NUSCENES_CLASSES))
    return dict(enumerate(classes))


def _mmdet3d_boxes(r: dict, where: str) -> np.ndarray:
    """``(N, 7)`` ``bbox_3d`` rows of a v1.x record's instances."""
    return box_rows([inst["bbox_3d"] for inst in r.get("instances", [])], where, "instances' bbox_3d", 7, exact=False)


def _mmdet3d_record(
    r: dict, where: str, boxes7: np.ndarray, *, id_to_name: dict[int, str], prefix: dict[str, str], lidar2cam_fixed: bool
) -> dict:
    lidar = r.get("lidar_points", {})
    if "lidar_path" not in lidar:
        raise ValueError(f"{where}: no lidar_points.lidar_path")
    key_time = float(r.get("timestamp", 0.0))
    lidar2ego = check_matrix(lidar.get("lidar2ego", np.eye(4)), (4, 4), f"{where}: lidar_points.lidar2ego", rigid=True)
    ego2global = check_matrix(r.get("ego2global", np.eye(4)), (4, 4), f"{where}: ego2global", rigid=True)
    sweeps = [
        {
            "path": relative_path(sw["lidar_points"]["lidar_path"], prefix.get("sweeps")),
            "sensor2lidar": _sweep_to_lidar(sw, lidar2ego, ego2global, f"{where}: lidar_sweeps[{j}]"),
            "time_lag": key_time - float(sw["timestamp"]),
        }
        for j, sw in enumerate(r.get("lidar_sweeps", []) or [])
    ]
    cams = {}
    for name in CAMERA_NAMES:
        cam = (r.get("images") or {}).get(name)
        if not cam or cam.get("img_path") is None:
            continue
        here = f"{where}: images[{name!r}]"
        intrinsics = check_matrix(np.asarray(cam["cam2img"], dtype=np.float64)[:3, :3], (3, 3), f"{here}.cam2img")
        lidar2cam = check_matrix(cam["lidar2cam"], (4, 4), f"{here}.lidar2cam", rigid=True)
        camera2lidar = np.linalg.inv(lidar2cam)
        if lidar2cam_fixed:
            camera2lidar[:3, 3] = -lidar2cam[:3, 3]
        cams[name] = {
            "path": relative_path(cam["img_path"], prefix.get(name)),
            "intrinsics": intrinsics,
            "camera2lidar": camera2lidar,
            "lidar2image": lidar_to_image(intrinsics, camera2lidar),
            "timestamp": float(cam.get("timestamp", key_time)),
            "sample_data_token": cam.get("sample_data_token", ""),
        }
    instances = r.get("instances", [])
    m = len(instances)
    labels, names = _labels_to_ours([_label_of(inst) for inst in instances], id_to_name)
    velocity, velocity_valid = velocities([inst.get("velocity", [np.nan, np.nan]) for inst in instances], m, where)
    num_lidar = np.array([inst.get("num_lidar_pts", -1) for inst in instances], dtype=np.int64)
    num_radar = np.array([inst.get("num_radar_pts", -1) for inst in instances], dtype=np.int64)
    record = {
        "token": r.get("token", ""),
        "scene_name": r.get("scene_name", ""),
        "timestamp": key_time,
        "lidar_token": lidar.get("sample_data_token", ""),
        "lidar_path": relative_path(lidar["lidar_path"], prefix.get("pts")),
        "lidar2ego": lidar2ego,
        "ego2global": ego2global,
        "sweeps": sweeps,
        "cams": cams,
        "gt_labels": labels,
        "gt_names": names,
        "num_lidar_pts": num_lidar,
        "num_radar_pts": num_radar,
        "valid_flag": np.array(
            [inst.get("bbox_3d_isvalid", n_l + n_r > 0) for inst, n_l, n_r in zip(instances, num_lidar, num_radar)],
            dtype=bool,
        ),
    }
    return finish_record(record, boxes7, velocity, velocity_valid, where)


def _lidar2cam_translation_is_negated(raw: list[dict], margin: float = 0.2) -> bool:
    """True when a v1.x file's ``lidar2cam`` translations are ``-c`` (``c`` = camera position).

    Some early mmdetection3d v1.x converters wrote ``lidar2cam = [R^T | -t]`` instead of
    ``[R^T | -R^T t]``. ``inv(lidar2ego) @ cam2ego`` gives each camera's position up to
    the ego motion between the camera and LiDAR times; the file is judged buggy when for
    most cameras ``-t`` is closer to it than the file's own reading by more than
    ``margin`` metres. Files without ``cam2ego`` are taken as they are.
    """
    votes = []
    for r in raw:
        try:
            votes += _lidar2cam_votes(r, margin)
        except (ValueError, TypeError, IndexError, AttributeError):  # malformed: parsing the record names it
            continue
    return bool(votes) and float(np.mean(votes)) > 0.5


def _lidar2cam_votes(r: dict, margin: float) -> list[bool]:
    """Per camera of a v1.x record with ``cam2ego``: whether ``-t`` is the better camera position."""
    if r.get("lidar_points", {}).get("lidar2ego") is None:
        return []
    lidar2ego = np.asarray(r["lidar_points"]["lidar2ego"], dtype=np.float64)
    votes = []
    for cam in (r.get("images") or {}).values():
        if not cam or cam.get("cam2ego") is None or cam.get("lidar2cam") is None:
            continue
        lidar2cam = np.asarray(cam["lidar2cam"], dtype=np.float64)
        expected = (np.linalg.inv(lidar2ego) @ np.asarray(cam["cam2ego"], dtype=np.float64))[:3, 3]
        as_file = np.linalg.inv(lidar2cam)[:3, 3]
        votes.append(np.linalg.norm(-lidar2cam[:3, 3] - expected) + margin < np.linalg.norm(as_file - expected))
    return votes


def _sweep_to_lidar(sweep: dict, lidar2ego: np.ndarray, ego2global: np.ndarray, where: str) -> np.ndarray:
    """Sweep LiDAR -> keyframe LiDAR of a v1.x ``lidar_sweeps`` entry.

    From the sweep's own poses when it has them (exact), else the inverse of the
    stored keyframe -> sweep matrix (``lidar2sensor``; older files call it ``lidar2cam``).
    """
    points = sweep.get("lidar_points", {})
    if sweep.get("ego2global") is not None and points.get("lidar2ego") is not None:
        pose = [check_matrix(m, (4, 4), f"{where}.{k}", rigid=True) for m, k in ((sweep["ego2global"], "ego2global"),
                                                                              (points["lidar2ego"], "lidar_points.lidar2ego"))]  # fmt: skip
        return np.linalg.inv(ego2global @ lidar2ego) @ pose[0] @ pose[1]
    for key in ("lidar2sensor", "lidar2cam"):
        if points.get(key) is not None:
            return np.linalg.inv(check_matrix(points[key], (4, 4), f"{where}.lidar_points.{key}", rigid=True))
    raise ValueError(f"{where}: a lidar_sweeps entry has neither poses nor lidar2sensor")
