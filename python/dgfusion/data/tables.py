"""Checks of nuScenes JSON tables: the fields the devkit and the info builder read.

A malformed table (a record without a field, a field of the wrong type, a zero rotation
quaternion, a file that is not JSON) is a ``ValueError`` naming the file, the record and
the field, instead of a ``KeyError`` or ``TypeError`` from deep inside the devkit.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# A field check returns what is wrong with a value, or None.
Check = Callable[[Any], "str | None"]
_REAL = (int, float)


@dataclass(frozen=True)
class Field:
    """A field's check on one value, and the same check on a whole column at once (fast)."""

    one: Check
    column: Callable[[list], bool]


def _numbers(n: int, nonzero: bool = False) -> Field:
    """``n`` finite numbers per value (``n = 0``: one number, not a list); ``nonzero``: not all 0."""

    def one(v: Any) -> str | None:
        items = [v] if n == 0 else v if isinstance(v, list) and len(v) == n else None
        ok = items is not None and all(type(x) in _REAL and math.isfinite(x) for x in items)
        if not ok:
            return "expected a finite number" if n == 0 else f"expected {n} finite numbers"
        # (w, x, y, z) of zeros is no rotation (pyquaternion would give yaw 0).
        return "a zero quaternion is not a rotation" if nonzero and not any(items) else None

    def column(values: list) -> bool:
        if n and not all(type(v) is list and len(v) == n for v in values):
            return False
        flat = [x for v in values for x in v] if n else values
        if not all(type(x) in _REAL for x in flat):
            return False
        array = np.asarray(flat, dtype=np.float64)
        return bool(np.isfinite(array).all()) and (not nonzero or bool(array.reshape(-1, n).any(axis=1).all()))

    return Field(one, column)


def _typed(kind: type, message: str) -> Field:
    return Field(lambda v: None if type(v) is kind else message, lambda values: all(type(v) is kind for v in values))


def _tokens_of(v: Any) -> bool:
    return type(v) is list and all(type(t) is str for t in v)


def _intrinsic(v: Any) -> str | None:
    # Cameras have a 3 x 3 matrix; LiDAR and radar an empty list.
    if v == [] or (isinstance(v, list) and len(v) == 3 and all(V3.one(row) is None for row in v)):
        return None
    return "expected a 3 x 3 matrix or []"


T = _typed(str, "expected a string")
N, V3, Q = _numbers(0), _numbers(3), _numbers(4, nonzero=True)
COUNT = _typed(int, "expected an integer")
TOKENS = Field(lambda v: None if _tokens_of(v) else "expected a list of tokens", lambda values: all(map(_tokens_of, values)))
INTRINSIC = Field(_intrinsic, lambda values: not any(map(_intrinsic, values)))

#: Per table, the fields read downstream and their checks (optional fields are absent).
SCHEMA: dict[str, dict[str, Field]] = {
    "attribute": {"token": T, "name": T},
    "calibrated_sensor": {"token": T, "sensor_token": T, "translation": V3, "rotation": Q, "camera_intrinsic": INTRINSIC},
    "category": {"token": T, "name": T},
    "ego_pose": {"token": T, "timestamp": N, "translation": V3, "rotation": Q},
    "instance": {"token": T, "category_token": T, "first_annotation_token": T, "last_annotation_token": T},
    "log": {"token": T, "location": T},
    "map": {"token": T, "log_tokens": TOKENS, "filename": T},
    "sample": {"token": T, "timestamp": N, "scene_token": T, "prev": T, "next": T},
    "sample_annotation": {
        "token": T, "sample_token": T, "instance_token": T, "attribute_tokens": TOKENS, "visibility_token": T,
        "translation": V3, "size": V3, "rotation": Q, "prev": T, "next": T, "num_lidar_pts": COUNT,
        "num_radar_pts": COUNT,
    },
    "sample_data": {
        "token": T, "sample_token": T, "ego_pose_token": T, "calibrated_sensor_token": T, "timestamp": N,
        "filename": T, "is_key_frame": _typed(bool, "expected true or false"), "prev": T, "next": T,
    },
    "scene": {"token": T, "name": T, "log_token": T, "first_sample_token": T, "last_sample_token": T},
    "sensor": {"token": T, "channel": T, "modality": T},
    "visibility": {"token": T, "level": T},
}  # fmt: skip


def check_records(table: str, records: Any, where: str) -> None:
    """``ValueError`` for the first record of ``table`` (read from ``where``) that breaks :data:`SCHEMA`."""
    if not isinstance(records, list):
        raise ValueError(f"{where}: expected a list of records, got a {type(records).__name__}")
    fields = SCHEMA.get(table, {})
    if all(type(r) is dict for r in records) and all(_column_ok(records, name, f) for name, f in fields.items()):
        return  # column by column: ~3 s for the 1.2M annotations of v1.0-trainval on 2 slow cores
    for i, record in enumerate(records):  # find and name the first problem
        if not isinstance(record, dict):
            raise ValueError(f"{where}: record {i} is a {type(record).__name__}, expected an object")
        missing = fields.keys() - record.keys()
        if missing:
            raise ValueError(f"{where}: record {i} ({_name(record)}) has no field {sorted(missing)[0]!r}")
        for name, field in fields.items():
            problem = field.one(record[name])
            if problem:
                raise ValueError(f"{where}: record {i} ({_name(record)}) field {name!r} = {record[name]!r}: {problem}")


def _column_ok(records: list[dict], name: str, field: Field) -> bool:
    try:
        values = [r[name] for r in records]
    except KeyError:
        return False
    return field.column(values)


def check_loaded_tables(nusc: Any, table_dir: Path) -> None:
    """Checks the tables of :data:`SCHEMA` as the devkit loaded them (``nusc.<table>``)."""
    for table in SCHEMA:
        check_records(table, getattr(nusc, table), str(_table_path(table_dir, table)))


def check_table_files(table_dir: Path) -> None:
    """Parses and checks every table of :data:`SCHEMA` present in ``table_dir`` (the slow path, for errors)."""
    for table in SCHEMA:
        path = _table_path(table_dir, table)
        if not path.is_file():
            continue
        try:
            records = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        check_records(table, records, str(path))


def _table_path(table_dir: Path, table: str) -> Path:
    return table_dir / f"{table}.json"


def _name(record: dict) -> str:
    token = record.get("token")
    return f"token {token!r}" if isinstance(token, str) else "no token"
