"""What the info-file readers share: the data-only unpickling, paths, per-box defaults.

Fields a source does not carry get these defaults: ``scene_name`` / ``lidar_token`` /
tokens ``""``, ``visibility`` 0, ``attributes`` ``""``, ``hardness`` ``"unknown"``,
``num_*_pts`` -1, ``sweeps`` ``[]``, velocity 0 with ``velocity_valid`` False where the
file has NaN. Every instance of the file is kept, in its order.

Paths: a path that contains a ``samples/`` or ``sweeps/`` folder is cut to start
there (legacy files store ``./data/nuscenes/samples/...``); a bare file name (the
mmdetection3d v1.x style) gets the folder of its sensor from ``data_prefix`` (the
mmdetection3d default is :data:`~dgfusion.data.readers.mmdet3d.MMDET3D_NUSCENES_PREFIX`;
``None`` keeps bare names, i.e. files lie directly in the data root).
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from dgfusion.checks import require_file
from dgfusion.conventions import CLASS_TO_LABEL
from dgfusion.data.geometry import wrap_angle
from dgfusion.data.records import validate_record
from dgfusion.fileio import ForbiddenGlobalError, load_data_pickle


def read_pickle(path: str | Path) -> Any:
    """Unpickles ``path`` with :func:`dgfusion.fileio.load_data_pickle` (numpy arrays, numpy
    scalars and builtin containers only: a file naming any other global is refused, never
    run); ``FileNotFoundError`` / ``ValueError`` naming the file."""
    path = require_file(path, "info file")
    try:
        with path.open("rb") as f:
            return load_data_pickle(f)
    except ForbiddenGlobalError as exc:
        raise ValueError(f"info file {path} is refused: {exc}; an info file holds numpy arrays and plain values only") from None
    # A corrupt byte can make the unpickler fail in many ways (a huge length, a bad opcode argument).
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError, TypeError, LookupError,
            OverflowError, MemoryError) as exc:  # fmt: skip
        raise ValueError(f"info file {path} is not a readable pickle: {type(exc).__name__}: {exc}") from None


def relative_path(path: str, prefix: str | None = None) -> str:
    """A file path as stored in our records (see the module docstring)."""
    parts = PurePosixPath(str(path).replace("\\", "/")).parts
    for anchor in ("samples", "sweeps"):
        if anchor in parts:
            return str(PurePosixPath(*parts[parts.index(anchor) :]))
    if len(parts) == 1 and prefix:
        return f"{prefix.rstrip('/')}/{parts[0]}"
    return str(PurePosixPath(*parts)) if parts else ""


def read_each(raw: list, where: str, parse, per_item: Sequence[Any] | None = None) -> list[Any]:
    """``parse(item, where[, per_item[i]])`` for each item of ``raw``; ``ValueError`` naming ``where[i]``
    and what is malformed."""
    records = []
    for i, r in enumerate(raw):
        here = f"{where}[{i}]"
        if not isinstance(r, dict):
            raise ValueError(f"{here}: expected a dict, got a {type(r).__name__}")
        try:
            records.append(parse(r, here) if per_item is None else parse(r, here, per_item[i]))
        except KeyError as exc:
            raise ValueError(f"{here}: missing field {exc.args[0]!r}") from None
        except (TypeError, IndexError, AttributeError) as exc:  # a field of the wrong type or shape
            raise ValueError(f"{here}: malformed record ({type(exc).__name__}: {exc})") from None
        except ValueError as exc:  # numpy's and pyquaternion's messages name no record
            raise (exc if here in str(exc) else ValueError(f"{here}: {exc}")) from None
    return records


def velocities(values, m: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 2)`` velocities (non-finite ones as 0) and whether each is known."""
    try:
        v = np.asarray(values, dtype=np.float64) if m else np.zeros((0, 2))
    except (TypeError, ValueError):  # ragged rows, strings
        raise ValueError(f"{where}: velocities are not an ({m}, 2) array of numbers") from None
    if v.ndim != 2 or v.shape[0] != m or v.shape[1] < 2:
        raise ValueError(f"{where}: velocities have shape {v.shape}, expected ({m}, 2)")
    v = v[:, :2]
    valid = np.all(np.isfinite(v), axis=1)
    return np.where(valid[:, None], v, 0.0), valid


def box_rows(value, where: str, field: str, cols: int, exact: bool = True) -> np.ndarray:
    """``value`` as ``(N, cols)`` float64 (``exact=False``: at least ``cols`` columns, the first kept)."""
    try:
        boxes = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):  # ragged rows, strings
        raise ValueError(f"{where}: {field} is not an array of numbers") from None
    if boxes.size == 0:
        return boxes.reshape(0, cols)
    if boxes.ndim != 2 or boxes.shape[1] < cols or (exact and boxes.shape[1] != cols):
        raise ValueError(f"{where}: {field} has shape {boxes.shape}, expected (N, {cols}{'' if exact else '+'})")
    return boxes[:, :cols]


def finish_record(record: dict, boxes7: np.ndarray, velocity: np.ndarray, velocity_valid: np.ndarray, where: str) -> dict:
    """Fills the 9-dim boxes and per-box defaults, then validates the record (the one check of a file's record)."""
    m = boxes7.shape[0]
    boxes = np.zeros((m, 9), dtype=np.float64)
    boxes[:, :7] = boxes7
    boxes[:, 6] = wrap_angle(boxes[:, 6])
    boxes[:, 7:9] = velocity
    record["gt_boxes"] = boxes.astype(np.float32)
    record["velocity_valid"] = velocity_valid
    defaults = {
        "visibility": np.zeros(m, dtype=np.int64),
        "attributes": [""] * m,
        "instance_tokens": [""] * m,
        "ann_tokens": [""] * m,
        "hardness": ["unknown"] * m,
    }
    for key, value in defaults.items():
        record.setdefault(key, value)
    validate_record(record, where)
    return record


def name_labels(names: list[str]) -> np.ndarray:
    """Our labels of detection class names (-1 for any other name)."""
    return np.array([CLASS_TO_LABEL.get(n, -1) for n in names], dtype=np.int64)


def point_counts(r: dict, m: int) -> dict[str, np.ndarray]:
    """``num_lidar_pts`` / ``num_radar_pts`` (-1 when absent) and ``valid_flag`` (the file's, else counts > 0)."""
    num_lidar = np.asarray(r.get("num_lidar_pts", np.full(m, -1)), dtype=np.int64).reshape(-1)
    num_radar = np.asarray(r.get("num_radar_pts", np.full(m, -1)), dtype=np.int64).reshape(-1)
    computed = (np.maximum(num_lidar, 0) + np.maximum(num_radar, 0)) > 0 if len(num_lidar) == len(num_radar) else np.ones(m, bool)
    return {
        "num_lidar_pts": num_lidar,
        "num_radar_pts": num_radar,
        "valid_flag": np.asarray(r.get("valid_flag", computed), dtype=bool).reshape(-1),
    }
