"""Info records: the schema every reader returns, and its one validation.

Records enter at the readers (:mod:`dgfusion.data.readers`: nuScenes tables through the
devkit, our info files and those of mmdetection3d and OpenPCDet), and each reader
validates every record it returns, once, with :func:`validate_record`. Code downstream
(saving, the dataset, GT-sampling) trusts them; records built by hand go through
:func:`validate_records` first.

Schema (every reader returns exactly these keys; ``M`` = number of boxes)
-------------------------------------------------------------------------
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

Every array is numpy; a record pickles as is. An info file of these records carries
``{"format": INFO_FORMAT, "schema": INFO_SCHEMA}`` in its metadata
(:mod:`dgfusion.data.infos`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dgfusion.conventions import CLASS_NAMES

INFO_FORMAT = "dgfusion-infos"
INFO_SCHEMA = 1
HARDNESS_VALUES = ("lidar_hard", "camera_hard", "easy", "unknown")

RECORD_KEYS = (
    "token", "scene_name", "timestamp", "lidar_token", "lidar_path", "lidar2ego", "ego2global",
    "sweeps", "cams", "gt_boxes", "velocity_valid", "gt_labels", "gt_names", "num_lidar_pts",
    "num_radar_pts", "valid_flag", "visibility", "attributes", "instance_tokens", "ann_tokens",
    "hardness",
)  # fmt: skip
PER_BOX_KEYS = ("gt_labels", "gt_names", "num_lidar_pts", "num_radar_pts", "valid_flag", "visibility", "attributes",
                "instance_tokens", "ann_tokens", "hardness", "velocity_valid")  # fmt: skip


def validate_records(records: list[dict[str, Any]], where: str = "infos") -> list[dict[str, Any]]:
    """:func:`validate_record` of each record (named ``where[i]``); returns ``records``."""
    for i, record in enumerate(records):
        validate_record(record, f"{where}[{i}]")
    return records


def validate_record(record: Any, where: str = "info record") -> None:
    """Checks one record against the schema (module docstring); ``ValueError`` naming the sample and field.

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
