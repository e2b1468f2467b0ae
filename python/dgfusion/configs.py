"""Named configs: the paper's settings and CPU-sized ones.

``bevfusion_paper`` / ``dgfusion_paper`` carry every number of the paper's
Implementation section; ``*_small`` are sized so that a training step on 2 CPU
cores takes about a second.
"""

from __future__ import annotations

from typing import Callable

from dgfusion.config import DetectorConfig
from dgfusion.models.instance.config import DGFusionConfig


def bevfusion_paper() -> DetectorConfig:
    return DetectorConfig(name="bevfusion_paper")


def bevfusion_small() -> DetectorConfig:
    return DetectorConfig(name="bevfusion_small")


def dgfusion_paper() -> DetectorConfig:
    cfg = bevfusion_paper()
    cfg.name = "dgfusion_paper"
    cfg.dgfusion = DGFusionConfig()
    return cfg


def dgfusion_small() -> DetectorConfig:
    cfg = bevfusion_small()
    cfg.name = "dgfusion_small"
    cfg.dgfusion = DGFusionConfig()
    return cfg


NAMED_CONFIGS: dict[str, Callable[[], DetectorConfig]] = {
    "bevfusion_paper": bevfusion_paper,
    "bevfusion_small": bevfusion_small,
    "dgfusion_paper": dgfusion_paper,
    "dgfusion_small": dgfusion_small,
}


def get_config(name: str) -> DetectorConfig:
    """A fresh copy of the named config."""
    try:
        return NAMED_CONFIGS[name]()
    except KeyError:
        raise ValueError(f"config: unknown name {name!r} (known: {', '.join(NAMED_CONFIGS)})") from None
