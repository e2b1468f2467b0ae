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
import re
from pathlib import Path
from typing import Any

from dgfusion.checks import require_dir, require_file
from dgfusion.conventions import CLASS_NAMES
from dgfusion.data.geometry import lidar_to_image, pad_intrinsics, pose_matrix, wrap_angle
from dgfusion.data.nuscenes_splits import SPLIT_FILE, find_split_file, find_version, split_scenes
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
from dgfusion.fileio import ForbiddenGlobalError, atomic_write, load_data_pickle, remove_temporaries

# What this module defined before the data stage was split up stays importable from here.
__all__ = [
    "HARDNESS_VALUES", "INFO_FORMAT", "INFO_SCHEMA", "LIDAR_CHANNEL", "MIN_ROTATION_DET", "PER_BOX_KEYS", "RECORD_KEYS",
    "SPLIT_FILE", "check_matrix", "create_infos", "detection_label", "find_split_file", "info_candidates",
    "lidar_to_image", "load_infos", "open_nuscenes", "pad_intrinsics", "pose_matrix", "resolve_infos", "sample_info",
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


def info_candidates(data_root: str | Path, split: str, work_dir: str | Path | None) -> list[Path]:
    """The info files looked for, in order."""
    paths = [Path(data_root) / f"dgfusion_infos_{split}.pkl"]
    if work_dir is not None:
        paths.append(Path(work_dir) / f"infos_{split}.pkl")
    return paths


def resolve_infos(
    data_root: str | Path,
    infos: str | Path | None,
    split: str,
    work_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Info records of ``split``: the info file ``infos`` if given, else the first of
    :func:`info_candidates` that exists (``DATA_ROOT/dgfusion_infos_S.pkl``, then ``WORK_DIR/infos_S.pkl``
    from an earlier run), else created from the devkit tables in ``DATA_ROOT/<version>/`` into
    ``WORK_DIR/infos_S.pkl`` (written atomically; the orphaned temporary file of a creation killed
    part-way is removed). Every file is read through the data-only unpickler; a data root with
    neither info files nor tables is an error naming the paths looked at."""
    if infos is not None:
        return load_infos(require_file(infos, "--infos: info file"))
    root = require_dir(data_root, "--data-root:")
    candidates = info_candidates(root, split, work_dir)
    for path in candidates:
        if path.is_file():
            return load_infos(path)
    try:
        version = find_version(root)
    except FileNotFoundError:
        looked = ", ".join(str(p) for p in candidates)
        raise FileNotFoundError(
            f"--data-root {root}: no info file for split {split!r} (looked for {looked}) and no nuScenes tables "
            f"(<version>/sample.json) to create one; pass --infos or run dgfusion create-infos"
        ) from None
    out = candidates[-1] if work_dir is not None else None
    if out is not None:  # the temporary file of a creation killed part-way
        remove_temporaries(out.parent, re.compile(re.escape(out.name)))
    return create_infos(root, version, split, out_path=out)
