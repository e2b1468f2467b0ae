"""The engine's datasets: the dataset of a split, a selection of its samples, and index checks.

Where the info records come from (an info file, or a nuScenes root turned into one) is
:func:`dgfusion.data.infos.resolve_infos`, re-exported here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from dgfusion.config.detector import DetectorConfig
from dgfusion.data.infos import info_candidates, resolve_infos  # noqa: F401 (re-exported)


def select_tokens(records: Sequence[dict[str, Any]], tokens: Sequence[str]) -> list[dict[str, Any]]:
    """The records of ``tokens``, in that order; an unknown token is an error naming it."""
    by_token = {r["token"]: r for r in records}
    unknown = [t for t in tokens if t not in by_token]
    if unknown:
        raise ValueError(f"--samples: sample token(s) not in the infos: {', '.join(unknown[:5])}")
    return [by_token[t] for t in tokens]


def check_index(index: int, dataset, where: str = "the dataset") -> None:
    """``--index`` must name a sample of ``dataset`` (``where``, e.g. ``"split 'val'"``); no negative indices."""
    if not 0 <= index < len(dataset):
        raise ValueError(f"--index {index} out of range ({where} has {len(dataset)} samples)")


def build_dataset(
    cfg: DetectorConfig,
    data_root: str | Path,
    infos: str | Path | Sequence[dict[str, Any]] | None,
    split: str,
    training: bool,
    work_dir: str | Path | None = None,
):
    """``NuScenesDataset`` of ``split`` (records given directly, an info file, or found/created);
    a LiDAR-only detector's (``cfg.camera`` None) loads no images."""
    from dgfusion.data.dataset import NuScenesDataset

    records = list(infos) if isinstance(infos, (list, tuple)) else resolve_infos(data_root, infos, split, work_dir)
    return NuScenesDataset(
        records, data_root, cfg.data, cfg.voxel, training=training, seed=cfg.train.seed, load_images=cfg.camera is not None
    )
