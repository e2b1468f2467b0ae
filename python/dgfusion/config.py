"""Typed configs: one dataclass tree per detector, loadable from YAML.

``DetectorConfig`` gathers the stage configs; each stage's dataclass lives with
its stage (``data.config``, ``models.config``, ``models.dgfusion.config``,
``engine.config``). :func:`from_dict` is strict: an unknown key or a value of the
wrong type is a ``ValueError`` naming the dotted key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from dgfusion.data.config import DataConfig, VoxelConfig
from dgfusion.engine.config import TrainConfig
from dgfusion.models.config import (
    BevBackboneConfig,
    CameraEncoderConfig,
    FuserConfig,
    HeadConfig,
    LidarEncoderConfig,
)
from dgfusion.models.dgfusion.config import DGFusionConfig

T = TypeVar("T")


@dataclass
class DetectorConfig:
    """A whole detector: BEVFusion when ``dgfusion`` is None, DGFusion otherwise, and the
    LiDAR-only TransFusion-L when ``camera`` and ``fuser`` are None (its BEV backbone then
    reads ``F_L`` directly)."""

    name: str = "bevfusion_small"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    lidar: LidarEncoderConfig = field(default_factory=LidarEncoderConfig)
    camera: CameraEncoderConfig | None = field(default_factory=CameraEncoderConfig)
    fuser: FuserConfig | None = field(default_factory=FuserConfig)
    backbone: BevBackboneConfig = field(default_factory=BevBackboneConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    dgfusion: DGFusionConfig | None = None
    train: TrainConfig = field(default_factory=TrainConfig)


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Builds dataclass ``cls`` from a nested dict, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ValueError(f"config {prefix or '<root>'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"config: unknown key {prefix + unknown[0]!r} (known: {', '.join(sorted(names))})")
    kwargs = {key: _convert(hints[key], value, f"{prefix}{key}") for key, value in data.items()}
    return cls(**kwargs)


def merge(base: T, overrides: dict[str, Any], prefix: str = "") -> T:
    """Returns ``base`` with the (nested) ``overrides`` applied, checked like :func:`from_dict`."""
    current = to_dict(base)
    return from_dict(type(base), _deep_update(current, overrides), prefix)


def to_dict(config: Any) -> dict[str, Any]:
    """The config as plain nested dicts and lists (YAML-ready)."""
    return _plain(dataclasses.asdict(config))


def load_config(name_or_path: str | Path) -> DetectorConfig:
    """A named config (``bevfusion_small``, ``dgfusion_paper``, ...) or a YAML file.

    A YAML file may start from a named config with ``base: NAME`` and override
    any nested key.
    """
    from dgfusion.configs import NAMED_CONFIGS, get_config

    text = str(name_or_path)
    if text in NAMED_CONFIGS:
        return get_config(text)
    path = Path(text)
    if not path.is_file():
        raise FileNotFoundError(
            f"config: {text!r} is neither a named config ({', '.join(NAMED_CONFIGS)}) nor a YAML file"
        )
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config {path}: expected a mapping at the top level")
    base = data.pop("base", None)
    if base is None:
        return from_dict(DetectorConfig, data)
    return merge(get_config(base), data)


def save_config(config: DetectorConfig, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(config), sort_keys=False))


def _convert(hint: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _convert(a, value, key)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0])
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, f"{key}.")
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"config: {key} must be one of {list(args)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config: {key} expected a list, got {type(value).__name__} {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ValueError(f"config: {key} expected {len(args)} values, got {len(value)}")
            return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        elem = args[0] if args else Any
        converted = [_convert(elem, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(converted) if origin is tuple else converted
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"config: {key} expected a mapping, got {type(value).__name__}")
        return dict(value)
    if hint is Any:
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config: {key} expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config: {key} expected an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"config: {key} expected true/false, got {type(value).__name__} {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"config: {key} expected a string, got {type(value).__name__} {value!r}")
        return value
    return value


def _deep_update(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_update(out[key], value)
        else:
            out[key] = value
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
