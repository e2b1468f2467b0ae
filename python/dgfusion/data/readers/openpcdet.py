"""OpenPCDet's nuScenes info files (``create_nuscenes_info``): a plain list of dicts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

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
from dgfusion.data.readers.legacy import sensor2lidar_cams
from dgfusion.data.records import check_matrix

# A keyframe time above this is in microseconds (OpenPCDet writes seconds; 1e12 s is 30,000 years).
MICROSECONDS_ABOVE = 1e12


def read_openpcdet_infos(path: str | Path) -> list[dict[str, Any]]:
    """Reads an OpenPCDet nuScenes info pickle (``create_nuscenes_info``): a plain list of dicts.

    Per sample (``pcdet/datasets/nuscenes/nuscenes_utils.py``, ``fill_trainval_infos``):
    ``lidar_path`` and ``token``; ``timestamp`` in seconds (a value above
    :data:`MICROSECONDS_ABOVE` is read as microseconds); ``ref_from_car`` = inverse of
    LiDAR -> ego and ``car_from_global`` = inverse of ego -> global (4 x 4); ``sweeps``
    with ``lidar_path``, ``sample_data_token``, ``transform_matrix`` (sweep LiDAR ->
    keyframe LiDAR through the global frame) and ``time_lag`` (seconds); with
    ``with_cam``, ``cams`` as in legacy files (see :func:`~dgfusion.data.readers.legacy.sensor2lidar_cams`). Annotated
    splits add ``gt_boxes`` ``(N, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]`` already in our
    convention (LiDAR frame, z centre, velocity NaN where unknown), ``gt_names``
    (``"ignore"`` outside the 10 classes: read as ``"other"``), ``gt_boxes_token``,
    ``num_lidar_pts`` and ``num_radar_pts``; OpenPCDet has already dropped the boxes with
    no LiDAR and no radar point.

    OpenPCDet pads ``sweeps`` to ``max_sweeps - 1`` entries: a scene's first keyframe gets
    itself (``transform_matrix`` None), later ones repeat their oldest sweep. Neither is
    an earlier frame, so both are left out. No ``scene_name``, LiDAR token, visibility or
    attributes: the module defaults.
    """
    return openpcdet_records(read_pickle(path), path)


def openpcdet_records(content: Any, path: str | Path) -> list[dict[str, Any]]:
    """:func:`read_openpcdet_infos` of a file's unpickled ``content`` (``path`` names it in messages)."""
    if not isinstance(content, list):
        kind = type(content).__name__
        raise ValueError(f"info file {path}: not an OpenPCDet nuScenes info file (expected a list of dicts, got a {kind})")
    return read_each(content, f"info file {path}, list", _openpcdet_record)


def _openpcdet_sweeps(raw: list, where: str) -> list[dict]:
    sweeps, seen = [], set()
    for j, sw in enumerate(raw):
        if sw["transform_matrix"] is None:  # the keyframe itself: padding at a scene start
            continue
        key = sw.get("sample_data_token") or sw["lidar_path"]
        if key in seen:  # padding: the oldest sweep again
            continue
        seen.add(key)
        sweeps.append(
            {
                "path": relative_path(sw["lidar_path"]),
                "sensor2lidar": check_matrix(sw["transform_matrix"], (4, 4), f"{where}: sweeps[{j}].transform_matrix", rigid=True),
                "time_lag": float(sw["time_lag"]),
            }
        )
    return sweeps


def _openpcdet_record(r: dict, where: str) -> dict:
    key_time = float(r["timestamp"])
    key_time = key_time * 1e-6 if abs(key_time) > MICROSECONDS_ABOVE else key_time
    names = ["other" if n == "ignore" else n for n in map(str, r.get("gt_names", []))]
    m = len(names)
    boxes = box_rows(r.get("gt_boxes", np.zeros((0, 9))), where, "gt_boxes", 9)  # [x, y, z, l, w, h, yaw, vx, vy]
    if boxes.shape[0] != m:
        raise ValueError(f"{where}: {boxes.shape[0]} gt_boxes for {m} gt_names")
    velocity, velocity_valid = velocities(boxes[:, 7:9], m, where)
    record = {
        "token": str(r["token"]),
        "scene_name": "",
        "timestamp": key_time,
        "lidar_token": "",
        "lidar_path": relative_path(r["lidar_path"]),
        "lidar2ego": np.linalg.inv(check_matrix(r["ref_from_car"], (4, 4), f"{where}: ref_from_car", rigid=True)),
        "ego2global": np.linalg.inv(check_matrix(r["car_from_global"], (4, 4), f"{where}: car_from_global", rigid=True)),
        "sweeps": _openpcdet_sweeps(r.get("sweeps") or [], where),
        "cams": sensor2lidar_cams(r.get("cams")),
        "gt_labels": name_labels(names),
        "gt_names": names,
        **point_counts(r, m),
        "ann_tokens": [str(t) for t in r.get("gt_boxes_token", [""] * m)],
    }
    return finish_record(record, boxes[:, :7], velocity, velocity_valid, where)
