"""Info files: one plain dict (an info record) per keyframe, read once from a nuScenes root and reused.

``dgfusion create-infos --data-root D --version V --split S --out F`` writes them;
:func:`load_infos` reads them back (and also reads the info files of mmdetection3d and
OpenPCDet, see :mod:`dgfusion.data.readers`, which return the same records). The record
schema and its validation are in :mod:`dgfusion.data.records`, the split names in
:mod:`dgfusion.data.nuscenes_splits`.

Files written here are a pickle of ``{"metadata": {"format": "dgfusion-infos", "schema":
1, "version", "split", "data_root_name"}, "infos": [record, ...]}`` holding numpy arrays
and plain values only, written atomically; every info file is read through the
data-only unpickler of :mod:`dgfusion.fileio`, so a file that names any other global is
refused, never run (caches written before that rule have the same layout and read the
same way).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

from dgfusion.conventions import CLASS_NAMES
from dgfusion.data.geometry import lidar_to_image, pad_intrinsics, pose_matrix, wrap_angle
from dgfusion.data.nuscenes_splits import SPLIT_FILE, find_split_file, split_scenes
from dgfusion.data.readers import load_infos
from dgfusion.data.readers.nuscenes import LIDAR_CHANNEL, detection_label, open_nuscenes, read_nuscenes, sample_info
from dgfusion.data.records import (
    HARDNESS_VALUES,
    INFO_FORMAT,
    INFO_SCHEMA,
    MIN_ROTATION_DET,
    PER_BOX_KEYS,
    RECORD_KEYS,
    check_matrix,
    validate_record,
)
from dgfusion.fileio import ForbiddenGlobalError, atomic_write, load_data_pickle

# What this module defined before the data stage was split up stays importable from here.
__all__ = [
    "HARDNESS_VALUES", "INFO_FORMAT", "INFO_SCHEMA", "LIDAR_CHANNEL", "MIN_ROTATION_DET", "PER_BOX_KEYS", "RECORD_KEYS",
    "SPLIT_FILE", "check_matrix", "create_infos", "detection_label", "find_split_file",
    "lidar_to_image", "load_infos", "open_nuscenes", "pad_intrinsics", "pose_matrix", "sample_info",
    "save_infos", "split_scenes", "validate_record", "wrap_angle",
]  # fmt: skip


def create_infos(
    data_root: str | Path,
    version: str,
    split: str = "train",
    out_path: str | Path | None = None,
    max_sweeps: int = 10,
    check_files: bool = True,
) -> list[dict[str, Any]]:
    """Reads a nuScenes root with the devkit and returns (and optionally writes) info records.

    One record per keyframe of the split's scenes
    (:func:`~dgfusion.data.readers.nuscenes.read_nuscenes`: scenes in table order,
    samples in time order). ``check_files``: every referenced sensor file must exist
    (else ``FileNotFoundError`` naming the first missing one).
    """
    infos = read_nuscenes(data_root, version, split, max_sweeps, check_files)
    if out_path is not None:
        save_infos(infos, out_path, {"version": version, "split": split, "data_root_name": Path(data_root).name})
    return infos


def save_infos(infos: list[dict], out_path: str | Path, metadata: dict | None = None) -> Path:
    """Writes records (as the readers return them: validated) as a dgfusion info pickle,
    atomically (:func:`dgfusion.fileio.atomic_write`); returns the path.

    What is written must read back through the data-only unpickler: a record field holding
    any other object is a ``ValueError`` naming the object's global, and nothing is written.
    """
    out = Path(out_path)
    meta = {"format": INFO_FORMAT, "schema": INFO_SCHEMA, "class_names": CLASS_NAMES, **(metadata or {})}
    data = pickle.dumps({"metadata": meta, "infos": infos}, protocol=pickle.HIGHEST_PROTOCOL)
    try:
        load_data_pickle(data)
    except ForbiddenGlobalError as exc:
        raise ValueError(f"infos: not written to {out}: {exc}; records hold numpy arrays and plain values only") from None
    return atomic_write(out, lambda f: f.write(data))
