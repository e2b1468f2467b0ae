"""mmdetection3d v0.x / BEVFusion / OpenPCDet-era info files: ``{"infos": [...]}``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dgfusion.conventions import CAMERA_NAMES
from dgfusion.data.geometry import lidar_to_image, pose_matrix, wrap_angle
from dgfusion.data.readers.common import (
    box_rows,
    finish_record,
    name_labels,
    point_counts,
    read_each,
    read_pickle,
    relative_path,
    velocities,
)


def read_legacy_infos(path: str | Path) -> list[dict[str, Any]]:
    """Reads a legacy (mmdetection3d v0.x / BEVFusion / OpenPCDet-era) pickle ``{"infos": [...]}``.

    ``gt_boxes`` ``(N, 7)`` ``[x, y, z, w, l, h, -yaw - pi/2]`` (z centre), ``gt_velocity``
    ``(N, 2)`` LiDAR frame, ``gt_names`` detection names, quaternion poses, sweeps and
    cameras with ``sensor2lidar_rotation`` / ``_translation`` (``p_lidar = R p + t``) and
    ``cam_intrinsic`` (mmdetection3d v0.x; BEVFusion calls it ``camera_intrinsics``),
    timestamps in microseconds.
    """
    return legacy_records(read_pickle(path), path)


def legacy_records(content: Any, path: str | Path) -> list[dict[str, Any]]:
    """:func:`read_legacy_infos` of a file's unpickled ``content`` (``path`` names it in messages)."""
    if not isinstance(content, dict) or not isinstance(content.get("infos"), list):
        raise ValueError(f"info file {path}: not a legacy info file (no 'infos' list)")
    return read_each(content["infos"], f"info file {path}, infos", _legacy_record)


def legacy_to_boxes(legacy: np.ndarray) -> np.ndarray:
    """SECOND / mmdet3d v0.x ``(N, 7)`` ``[x, y, z, w, l, h, -yaw - pi/2]`` -> ours ``(N, 7)``.

    ``dx = l``, ``dy = w``, ``yaw = -r - pi/2`` wrapped to [-pi, pi).
    """
    legacy = np.asarray(legacy, dtype=np.float64).reshape(-1, 7)
    out = legacy.copy()
    out[:, 3], out[:, 4] = legacy[:, 4], legacy[:, 3]
    out[:, 6] = wrap_angle(-legacy[:, 6] - np.pi / 2)
    return out


def _rigid(rotation, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return m


def _legacy_record(r: dict, where: str) -> dict:
    key_time = float(r["timestamp"]) * 1e-6
    sweeps = [
        {
            "path": relative_path(sw["data_path"]),
            "sensor2lidar": _rigid(sw["sensor2lidar_rotation"], sw["sensor2lidar_translation"]),
            "time_lag": key_time - float(sw["timestamp"]) * 1e-6,
        }
        for sw in r.get("sweeps", [])
    ]
    names = [str(n) for n in r.get("gt_names", [])]
    m = len(names)
    boxes = box_rows(r.get("gt_boxes", np.zeros((0, 7))), where, "gt_boxes", 7)
    if boxes.shape[0] != m:
        raise ValueError(f"{where}: {boxes.shape[0]} gt_boxes for {m} gt_names")
    velocity, velocity_valid = velocities(r.get("gt_velocity", np.full((m, 2), np.nan)), m, where)
    record = {
        "token": r["token"],
        "scene_name": r.get("scene_name", ""),
        "timestamp": key_time,
        "lidar_token": r.get("lidar_token", ""),
        "lidar_path": relative_path(r["lidar_path"]),
        "lidar2ego": pose_matrix(r["lidar2ego_translation"], r["lidar2ego_rotation"]),
        "ego2global": pose_matrix(r["ego2global_translation"], r["ego2global_rotation"]),
        "sweeps": sweeps,
        "cams": sensor2lidar_cams(r.get("cams")),
        "gt_labels": name_labels(names),
        "gt_names": names,
        **point_counts(r, m),
    }
    return finish_record(record, legacy_to_boxes(boxes), velocity, velocity_valid, where)


def sensor2lidar_cams(cams: dict | None) -> dict[str, dict]:
    """Our ``cams`` from mmdetection3d v0.x / BEVFusion / OpenPCDet camera dicts.

    Those hold ``sensor2lidar_rotation`` / ``_translation`` (``p_lidar = R p + t``, through
    the global frame), ``cam_intrinsic`` (BEVFusion and OpenPCDet: ``camera_intrinsics``),
    ``data_path`` and ``timestamp`` in microseconds.
    """
    out = {}
    for name in CAMERA_NAMES:
        cam = (cams or {}).get(name)
        if cam is None:
            continue
        camera2lidar = _rigid(cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"])
        intrinsics = np.asarray(cam["cam_intrinsic"] if "cam_intrinsic" in cam else cam["camera_intrinsics"], dtype=np.float64)
        out[name] = {
            "path": relative_path(cam["data_path"]),
            "intrinsics": intrinsics,
            "camera2lidar": camera2lidar,
            "lidar2image": lidar_to_image(intrinsics, camera2lidar),
            "timestamp": float(cam["timestamp"]) * 1e-6,
            "sample_data_token": cam.get("sample_data_token", ""),
        }
    return out
