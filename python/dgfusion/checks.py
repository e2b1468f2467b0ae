"""Range checks of user-given numbers (options and config keys): a ``ValueError`` naming the
option or key and the value, raised before any work is done with it.

The comparisons are written so that NaN fails them. ``None`` passes: an option not given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable


def at_least(name: str, value: float | None, low: float) -> None:
    """Raises unless ``value >= low``."""
    if value is not None and not value >= low:
        raise ValueError(f"{name} must be >= {low:g}, got {value}")


def in_range(name: str, value: float | None, low: float, high: float) -> None:
    """Raises unless ``low <= value <= high``."""
    if value is not None and not low <= value <= high:
        raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value}")


def fields_at_least(config: Any, section: str, names: Iterable[str], low: int = 1) -> None:
    """Each named field of a config dataclass (a number or a tuple of numbers) is ``>= low``;
    the error names the dotted key ``section.name``."""
    for name in names:
        value = getattr(config, name)
        values = value if isinstance(value, (tuple, list)) else (value,)
        if not all(v >= low for v in values):
            raise ValueError(f"config: {section}.{name} must be >= {low}, got {value}")


def require_file(path: str | Path, what: str) -> Path:
    """``path`` when it is a file; else ``FileNotFoundError`` saying whether it is absent or a folder."""
    return _require(Path(path), what, Path.is_file, "a folder, not a file")


def require_dir(path: str | Path, what: str) -> Path:
    """``path`` when it is a folder; else ``FileNotFoundError`` saying whether it is absent or a file."""
    return _require(Path(path), what, Path.is_dir, "a file, not a folder")


def _require(path: Path, what: str, ok, other: str) -> Path:
    if ok(path):
        return path
    raise FileNotFoundError(f"{what} {path} {'is ' + other if path.exists() else 'does not exist'}")
