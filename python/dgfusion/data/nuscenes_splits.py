"""nuScenes versions and split rules, in one place: the data stage, the engine, the
evaluation and the tools all take them from here.

Versions: a data root holds one devkit table folder ``<version>/`` (``v1.0-mini``,
``v1.0-trainval``, ...); :func:`find_version` finds it.

A split has two names:

- the *info split* (``dgfusion create-infos --split``, ``train --split``, ``evaluate
  --eval-set``): ``all`` (every scene of the version); a key of the data root's
  :data:`SPLIT_FILE` (the synthetic generator's ``{"train": [scene names], "val": [...],
  "train_split": "mini_train", "val_split": "mini_val", ...}``), which also takes the
  devkit split names it records; else a devkit split name, where ``train`` / ``val`` of a
  ``*-mini`` version mean ``mini_train`` / ``mini_val`` (as in mmdetection3d);
- the *devkit split* (``DetectionEval``'s ``eval_set``): a predefined split of
  ``nuscenes.utils.splits`` or a custom split of ``<version>/splits.json`` (the devkit's
  own custom-split file, not the data root's).

The devkit is imported only when a rule needs its scene lists.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

MINI_VERSION = "v1.0-mini"
TRAINVAL_VERSION = "v1.0-trainval"
SPLIT_FILE = "splits.json"  # in the data root, written by dgfusion.data.synthetic

# The devkit's v1.0-mini scene names (nuscenes.utils.splits), copied so that small
# sets need not import the devkit; tests check they match.
MINI_TRAIN = ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
              "scene-1100")  # fmt: skip
MINI_VAL = ("scene-0103", "scene-0916")


def find_version(data_root: str | Path) -> str:
    """The devkit version folder (``v1.0-mini``, ...) under ``data_root``: the one holding ``sample.json``."""
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root {root} does not exist")
    versions = sorted(p.name for p in root.iterdir() if (p / "sample.json").is_file())
    if not versions:
        raise FileNotFoundError(f"data root {root}: no nuScenes tables (no <version>/sample.json)")
    if len(versions) > 1:
        raise ValueError(f"data root {root} holds several versions {versions}; name one")
    return versions[0]


def devkit_split(split: str, version: str) -> str:
    """Our split names -> the devkit's: ``val``/``train`` of a ``*-mini`` version are ``mini_val``/``mini_train``."""
    if version.endswith("mini") and split in ("train", "val"):
        return f"mini_{split}"
    return split


def find_split_file(data_root: str | Path) -> Path | None:
    """The synthetic generator's split file in ``data_root``, if any."""
    path = Path(data_root) / SPLIT_FILE
    return path if path.is_file() else None


def read_split_file(data_root: str | Path) -> tuple[Path, Any] | None:
    """``(path, parsed JSON)`` of ``data_root``'s split file, None without one; ``ValueError`` naming a
    file that is not JSON."""
    path = find_split_file(data_root)
    if path is None:
        return None
    try:
        return path, json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"split file {path} is not valid JSON: {exc}") from None


def _split_key(table: dict, split: str) -> str:
    """The split file's key of ``split``: itself, or ``train`` / ``val`` for the devkit names it records."""
    if split in table:
        return split
    return {table.get("train_split"): "train", table.get("val_split"): "val"}.get(split, split)


def split_scenes(data_root: str | Path, version: str, split: str, all_scene_names: list[str]) -> list[str]:
    """Scene names of the info split ``split`` (see the module docstring for the rules)."""
    if split == "all":
        return list(all_scene_names)
    split_file = read_split_file(data_root)
    if split_file is not None:
        path, table = split_file
        key = _split_key(table, split) if isinstance(table, dict) else split
        if not isinstance(table, dict) or not isinstance(table.get(key), list):
            keys = sorted(k for k, v in table.items() if isinstance(v, list)) if isinstance(table, dict) else []
            raise ValueError(f"split: {key!r} is not in split file {path} (has {keys})")
        return list(table[key])
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes()
    split = devkit_split(split, version)
    if split not in scenes:
        raise ValueError(f"split: unknown split {split!r}; expected one of {sorted(scenes) + ['all']}")
    return scenes[split]


def split_names(data_root: str | Path, eval_set: str, version: str) -> tuple[str, str]:
    """``eval_set`` -> (our info split, the devkit's split name).

    The synthetic generator's split file names both (``"val"`` and
    ``"val_split": "mini_val"``), so either spelling works; otherwise ``val``/``train``
    of a ``*-mini`` version are the devkit's ``mini_val``/``mini_train``.
    """
    split_file = read_split_file(data_root)
    if split_file is not None and isinstance(split_file[1], dict):
        table = split_file[1]
        ours = _split_key(table, eval_set)
        if ours in ("train", "val"):
            return ours, table.get(f"{ours}_split") or devkit_split(ours, version)
    return eval_set, devkit_split(eval_set, version)


def split_sample_tokens(nusc, eval_set: str) -> list[str]:
    """The sample tokens of the devkit split ``eval_set`` of the devkit's ``NuScenes`` object ``nusc``.

    Predefined splits come from ``nuscenes.utils.splits``; any other name from the
    dataset's ``<version>/splits.json`` (the devkit's custom splits).
    """
    from nuscenes.eval.common.loaders import get_samples_of_scenes
    from nuscenes.utils.splits import create_splits_scenes, get_scenes_of_custom_split, is_predefined_split

    if is_predefined_split(eval_set):
        scenes = create_splits_scenes()[eval_set]
    else:
        scenes = get_scenes_of_custom_split(eval_set, nusc)
    return get_samples_of_scenes(scenes, nusc)
