"""Where info records come from: one reader per source, each returning validated records.

- :mod:`~dgfusion.data.readers.nuscenes`: nuScenes tables through the devkit
  (:func:`read_nuscenes`, :func:`open_nuscenes`);
- :mod:`~dgfusion.data.readers.mmdet3d`: mmdetection3d v1.x, ``{"metainfo", "data_list"}``
  (:func:`read_mmdet3d_infos`);
- :mod:`~dgfusion.data.readers.legacy`: mmdetection3d v0.x / BEVFusion, ``{"infos": [...]}``
  (:func:`read_legacy_infos`);
- :mod:`~dgfusion.data.readers.openpcdet`: OpenPCDet's nuScenes files, a plain list
  (:func:`read_openpcdet_infos`);
- our own info files (:mod:`dgfusion.data.infos` writes them).

:func:`load_infos` tells the file formats apart (the one place that does). The record
schema and its validation are in :mod:`dgfusion.data.records`; the defaults for fields
a file does not carry and the path rules in :mod:`~dgfusion.data.readers.common`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dgfusion.data.readers.common import read_pickle, relative_path
from dgfusion.data.readers.legacy import legacy_records, legacy_to_boxes, read_legacy_infos
from dgfusion.data.readers.mmdet3d import (
    MMDET3D_NUSCENES_CLASSES,
    MMDET3D_NUSCENES_PREFIX,
    VEHICLE_CLASSES,
    BoxOrder,
    guess_box_order,
    mmdet3d_records,
    read_mmdet3d_infos,
)
from dgfusion.data.readers.nuscenes import open_nuscenes, read_nuscenes, sample_info
from dgfusion.data.readers.openpcdet import MICROSECONDS_ABOVE, openpcdet_records, read_openpcdet_infos
from dgfusion.data.records import INFO_FORMAT, INFO_SCHEMA, validate_records

__all__ = [
    "MICROSECONDS_ABOVE",
    "MMDET3D_NUSCENES_CLASSES",
    "MMDET3D_NUSCENES_PREFIX",
    "VEHICLE_CLASSES",
    "BoxOrder",
    "guess_box_order",
    "legacy_records",
    "legacy_to_boxes",
    "load_infos",
    "mmdet3d_records",
    "open_nuscenes",
    "openpcdet_records",
    "read_legacy_infos",
    "read_mmdet3d_infos",
    "read_nuscenes",
    "read_openpcdet_infos",
    "read_pickle",
    "relative_path",
    "sample_info",
]


def load_infos(path: str | Path) -> list[dict[str, Any]]:
    """Reads an info file: ours, mmdetection3d v1.x (``data_list``), legacy (``infos``) or
    OpenPCDet's (a plain list).

    The file is read once, through the data-only unpickler (:func:`read_pickle`).
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file
    when it is not a pickle, names a global that is not data, or has none of the known
    layouts.
    """
    content = read_pickle(path)
    if isinstance(content, dict) and "data_list" in content:
        return mmdet3d_records(content, path)
    if isinstance(content, list):
        return openpcdet_records(content, path)
    if isinstance(content, dict) and isinstance(content.get("infos"), list):
        if content.get("metadata", {}).get("format") != INFO_FORMAT:
            return legacy_records(content, path)
        schema = content["metadata"].get("schema")
        if schema != INFO_SCHEMA:
            raise ValueError(f"info file {path}: schema {schema}, this dgfusion reads schema {INFO_SCHEMA}")
        return validate_records(content["infos"], f"info file {path}, infos")
    kind = type(content).__name__ + (f" with keys {sorted(content)[:8]}" if isinstance(content, dict) else "")
    raise ValueError(f"info file {path}: expected a dict with 'infos' or 'data_list', or a list, got a {kind}")
