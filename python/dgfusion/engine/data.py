"""Where the engine's datasets come from: an info file, or a nuScenes root turned into one.

Lookup order for split ``S`` when no info file is given:

1. ``DATA_ROOT/dgfusion_infos_S.pkl`` (write it once with
   ``dgfusion create-infos --data-root D --version V --split S --out D/dgfusion_infos_S.pkl``);
2. ``WORK_DIR/infos_S.pkl`` from an earlier run;
3. created from the devkit tables in ``DATA_ROOT/<version>/`` into ``WORK_DIR/infos_S.pkl``
   (written atomically; the orphaned temporary file of a creation killed part-way is removed).

Every info file, a cache included, is read through the data-only unpickler of
:mod:`dgfusion.fileio`: a planted file that names code is refused, never run.

A data root with neither info files nor tables is an error naming the paths looked at.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

from dgfusion.checks import require_dir, require_file
from dgfusion.config.detector import DetectorConfig
from dgfusion.fileio import remove_temporaries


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
    """Info records of ``split`` (see the module docstring for where they come from)."""
    from dgfusion.data.infos import create_infos, load_infos
    from dgfusion.data.nuscenes_splits import find_version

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
