"""GT-sampling: a database of ground-truth objects and their points, pasted into training scans.

``dgfusion create-gt-database --data-root D [--infos F | --split train] [--out DIR]
[--num-sweeps 10]`` reads every record of the info file once, gathers the points of
the multi-sweep cloud inside each labelled box (the evaluation's sweep choice: the
most recent ones) and writes the database folder (data only, no pickle):

``meta.json``     ``{"format": "dgfusion-gt-database", "schema": 1, "num_sweeps",
                  "close_radius", "num_objects", "num_points", "objects_per_class"}``.
``objects.npz``   per object ``i``: ``boxes (K, 9)`` float32 in its sample's LiDAR frame,
                  ``labels (K,)`` int64, ``num_points (K,)`` int64, ``offsets (K + 1,)``
                  int64 (object ``i`` owns ``points[offsets[i]:offsets[i + 1]]``),
                  ``sample_tokens (K,)`` and ``instance_tokens (K,)`` (unicode).
``points.npy``    ``(N, 5)`` float32 ``x, y, z, intensity, time lag`` with ``x, y, z``
                  relative to the object's box centre (OpenPCDet's layout); read
                  memory-mapped.

The augmentation (:class:`GTSampler`, OpenPCDet's ``DataBaseSampler``): for each class
in :data:`~dgfusion.conventions.CLASS_NAMES` order, ``sample_groups[c]`` minus the
scan's boxes of that class (``limit_whole_scene``) objects are drawn without
replacement among the database objects with at least ``min_points[c]`` points; a
candidate whose BEV footprint overlaps (rotated IoU > 0, :func:`dgfusion.ops.boxes_iou_bev`)
a box of the scan, an object accepted before, or another candidate is dropped. The
accepted objects keep their place in their own sample's LiDAR frame; the scan's
points inside them are removed and their own points added, so every pasted box
holds exactly its database points. It runs in the sensor frame, before the global
LiDAR augmentation, as in OpenPCDet; training draws come from the dataset's
per-item generator.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dgfusion.conventions import CLASS_NAMES, NUM_CLASSES
from dgfusion.data.config import GTSamplingConfig
from dgfusion.data.infos import resolve_infos
from dgfusion.data.points import load_points

DATABASE_FORMAT = "dgfusion-gt-database"
DATABASE_SCHEMA = 1
META_FILE, OBJECTS_FILE, POINTS_FILE = "meta.json", "objects.npz", "points.npy"


# ----------------------------------------------------------------------------- geometry


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """``(N, >=3)`` points, ``(K, >=7)`` boxes -> ``(N, K)`` bool: point inside (or on) the box.

    Computed ``chunk`` points at a time, so the ``(chunk, K, 3)`` offsets stay small.
    """
    points, boxes = np.asarray(points), np.asarray(boxes, dtype=np.float64)
    out = np.zeros((len(points), len(boxes)), dtype=bool)
    if len(boxes) == 0:
        return out
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half = boxes[:, 3:6] / 2.0
    for start in range(0, len(points), chunk):
        d = points[start:start + chunk, None, :3].astype(np.float64) - boxes[None, :, :3]  # (n, K, 3)
        along = c * d[..., 0] + s * d[..., 1]
        across = -s * d[..., 0] + c * d[..., 1]
        out[start:start + chunk] = (np.abs(along) <= half[:, 0]) & (np.abs(across) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])
    return out


# ----------------------------------------------------------------------------- database


@dataclass
class GTDatabase:
    """The objects of a GT database (see the module docstring for the arrays)."""

    boxes: np.ndarray
    labels: np.ndarray
    num_points: np.ndarray
    offsets: np.ndarray
    points: np.ndarray
    sample_tokens: np.ndarray
    instance_tokens: np.ndarray
    num_sweeps: int
    close_radius: float

    def __len__(self) -> int:
        return int(len(self.labels))

    def object_points(self, i: int) -> np.ndarray:
        """``(n, 5)`` float32 points of object ``i`` in its sample's LiDAR frame."""
        pts = np.array(self.points[self.offsets[i]:self.offsets[i + 1]], dtype=np.float32)
        pts[:, :3] += self.boxes[i, :3]
        return pts


def build_gt_database(
    infos: Sequence[dict[str, Any]], data_root: str | Path, num_sweeps: int = 10, close_radius: float = 1.0, progress: bool = False
) -> GTDatabase:
    """The database of every labelled box of ``infos`` (label >= 0) with the points inside it."""
    if num_sweeps < 1:
        raise ValueError(f"--num-sweeps must be >= 1, got {num_sweeps}")
    boxes, labels, counts, chunks, tokens, instances = [], [], [], [], [], []
    records = infos
    if progress:
        from tqdm import tqdm

        records = tqdm(infos, desc="gt database", dynamic_ncols=True, mininterval=1.0)
    for info in records:
        gt = np.asarray(info["gt_boxes"], dtype=np.float32).reshape(-1, 9)
        keep = np.flatnonzero(np.asarray(info["gt_labels"]) >= 0)
        if len(keep) == 0:
            continue
        points, _ = load_points(info, Path(data_root), num_sweeps, close_radius, rng=None)
        member = points_in_boxes(points, gt[keep])
        for k, i in enumerate(keep):
            rel = points[member[:, k]].copy()
            rel[:, :3] -= gt[i, :3]
            boxes.append(gt[i])
            labels.append(int(info["gt_labels"][i]))
            counts.append(len(rel))
            chunks.append(rel)
            tokens.append(info["token"])
            instances.append(str(info["instance_tokens"][i]))
    offsets = np.concatenate(([0], np.cumsum(counts, dtype=np.int64))).astype(np.int64)
    return GTDatabase(
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 9),
        labels=np.asarray(labels, dtype=np.int64),
        num_points=np.asarray(counts, dtype=np.int64),
        offsets=offsets,
        points=np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 5), np.float32),
        sample_tokens=np.asarray(tokens, dtype=str),
        instance_tokens=np.asarray(instances, dtype=str),
        num_sweeps=int(num_sweeps),
        close_radius=float(close_radius),
    )


def write_gt_database(db: GTDatabase, out_dir: str | Path) -> Path:
    """Writes the three files of ``db`` into ``out_dir`` (created); returns the folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / POINTS_FILE, db.points, allow_pickle=False)
    np.savez(
        out / OBJECTS_FILE, boxes=db.boxes, labels=db.labels, num_points=db.num_points, offsets=db.offsets,
        sample_tokens=db.sample_tokens, instance_tokens=db.instance_tokens,
    )
    per_class = {name: int((db.labels == c).sum()) for c, name in enumerate(CLASS_NAMES)}
    meta = {
        "format": DATABASE_FORMAT, "schema": DATABASE_SCHEMA, "num_sweeps": db.num_sweeps, "close_radius": db.close_radius,
        "num_objects": len(db), "num_points": int(len(db.points)), "objects_per_class": per_class,
    }  # fmt: skip
    (out / META_FILE).write_text(json.dumps(meta, indent=2))
    return out


def load_gt_database(path: str | Path) -> GTDatabase:
    """Reads a database folder (points memory-mapped); errors name the folder and the file."""
    from dgfusion.checks import require_dir

    try:
        root = require_dir(path, "GT database")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{exc}: write it with dgfusion create-gt-database (or set data.gt_sampling.enabled: false)") from None
    try:
        meta = json.loads((root / META_FILE).read_text())
        if not isinstance(meta, dict) or meta.get("format") != DATABASE_FORMAT:
            raise ValueError(f"not a {DATABASE_FORMAT} file")
        if meta.get("schema") != DATABASE_SCHEMA:
            raise ValueError(f"schema {meta.get('schema')!r}, this version reads {DATABASE_SCHEMA}")
        with np.load(root / OBJECTS_FILE, allow_pickle=False) as objects:
            arrays = {key: objects[key] for key in ("boxes", "labels", "num_points", "offsets", "sample_tokens", "instance_tokens")}
        points = np.load(root / POINTS_FILE, mmap_mode="r", allow_pickle=False)
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"GT database {root}: {type(exc).__name__}: {exc}") from None
    k = len(arrays["labels"])
    if arrays["boxes"].shape != (k, 9) or arrays["offsets"].shape != (k + 1,) or points.ndim != 2 or points.shape[1] != 5:
        raise ValueError(f"GT database {root}: mis-shaped arrays (boxes {arrays['boxes'].shape}, points {points.shape})")
    if k and int(arrays["offsets"][-1]) != len(points):
        raise ValueError(f"GT database {root}: the offsets end at {int(arrays['offsets'][-1])}, {POINTS_FILE} holds {len(points)} points")
    return GTDatabase(**arrays, points=points, num_sweeps=int(meta["num_sweeps"]), close_radius=float(meta["close_radius"]))


def database_path(data_root: str | Path, cfg: GTSamplingConfig) -> Path:
    """``cfg.database`` resolved against the data root."""
    path = Path(cfg.database)
    return path if path.is_absolute() else Path(data_root) / path


# ----------------------------------------------------------------------------- augmentation


@dataclass
class Pasted:
    """What :meth:`GTSampler.paste` returns: the new scan and the boxes added to it."""

    points: np.ndarray  # (N', 5) float32
    boxes: np.ndarray  # (P, 9) float32, the pasted boxes only
    labels: np.ndarray  # (P,) int64
    num_points: np.ndarray  # (P,) int64, database points per pasted box


class GTSampler:
    """Draws database objects and pastes them into a scan (see the module docstring)."""

    def __init__(self, db: GTDatabase, cfg: GTSamplingConfig):
        self.db = db
        self.cfg = cfg
        self.pool = [np.flatnonzero((db.labels == c) & (db.num_points >= cfg.min_points[c])) for c in range(NUM_CLASSES)]

    def paste(
        self, points: np.ndarray, boxes: np.ndarray, labels: np.ndarray, rng: np.random.Generator
    ) -> Pasted:
        """``points (N, 5)``, the scan's boxes ``(M, >=7)`` and labels ``(M,)`` (all of them, for the
        collision test) -> the scan with the accepted objects pasted."""
        existing = np.asarray(boxes, dtype=np.float32)[:, :7].reshape(-1, 7)
        labels = np.asarray(labels, dtype=np.int64)
        chosen: list[int] = []
        for c in range(NUM_CLASSES):
            wanted = self.cfg.sample_groups[c] - (int((labels == c).sum()) if self.cfg.limit_whole_scene else 0)
            pool = self.pool[c]
            if wanted <= 0 or len(pool) == 0:
                continue
            candidates = rng.choice(pool, size=min(wanted, len(pool)), replace=False)
            accepted = candidates[self._collision_free(self.db.boxes[candidates, :7], existing)]
            existing = np.concatenate((existing, self.db.boxes[accepted, :7]))
            chosen += accepted.tolist()
        if not chosen:
            return Pasted(points, np.zeros((0, 9), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64))
        idx = np.asarray(chosen, dtype=np.int64)
        pasted_boxes = self.db.boxes[idx]
        kept = points[~points_in_boxes(points, pasted_boxes).any(axis=1)]
        objects = [self.db.object_points(int(i)) for i in idx]
        return Pasted(np.concatenate(objects + [kept]).astype(np.float32), pasted_boxes.copy(), self.db.labels[idx].copy(),
                      self.db.num_points[idx].copy())

    @staticmethod
    def _collision_free(candidates: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """``(P,)`` bool: the candidate overlaps neither an existing box nor another candidate (BEV IoU 0)."""
        from dgfusion.ops import boxes_iou_bev

        clash = np.zeros(len(candidates), dtype=bool)
        if len(existing):
            clash |= (boxes_iou_bev(candidates, existing) > 0).any(axis=1)
        among = boxes_iou_bev(candidates, candidates)
        np.fill_diagonal(among, 0.0)
        return ~(clash | (among > 0).any(axis=1))


def gt_sampling_epochs(cfg, steps_per_epoch: int) -> int:
    """Epochs (from 0) that use GT-sampling: all but the last ``fade_epochs`` of the run.

    The run's length is ``train.epochs``, or fewer when ``train.max_steps`` caps it, so a
    shortened run fades over its own last epochs.
    """
    epochs = cfg.train.epochs
    if cfg.train.max_steps is not None:
        epochs = min(epochs, math.ceil(cfg.train.max_steps / max(steps_per_epoch, 1)))
    return max(epochs - cfg.data.gt_sampling.fade_epochs, 0)


# ----------------------------------------------------------------------------- command


def create_gt_database(
    data_root: str | Path,
    *,
    infos: str | Path | None = None,
    split: str = "train",
    out: str | Path | None = None,
    num_sweeps: int = 10,
    close_radius: float = 1.0,
    progress: bool = True,
) -> Path:
    """Builds and writes the database of ``split`` (or of the info file ``infos``); returns its folder
    (default ``DATA_ROOT/dgfusion_gt_database_<split>``)."""
    records = resolve_infos(data_root, infos, split, work_dir=None)
    db = build_gt_database(records, data_root, num_sweeps=num_sweeps, close_radius=close_radius, progress=progress)
    return write_gt_database(db, Path(out) if out else Path(data_root) / f"dgfusion_gt_database_{split}")
