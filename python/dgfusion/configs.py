"""Kept for compatibility: the named configs, now in :mod:`dgfusion.config.presets`."""

from dgfusion.config.detector import DetectorConfig
from dgfusion.config.presets import (
    NAMED_CONFIGS,
    OPENPCDET_MOMS,
    bevfusion_paper,
    bevfusion_small,
    dgfusion_paper,
    dgfusion_small,
    get_config,
    lidar_only,
    load_config,
    openpcdet_bev_backbone,
    openpcdet_head,
    openpcdet_lidar,
    stage1_schedule,
    stage2_schedule,
    transfusion_l_paper,
    transfusion_l_small,
)

__all__ = [
    "NAMED_CONFIGS",
    "OPENPCDET_MOMS",
    "DetectorConfig",
    "bevfusion_paper",
    "bevfusion_small",
    "dgfusion_paper",
    "dgfusion_small",
    "get_config",
    "lidar_only",
    "load_config",
    "openpcdet_bev_backbone",
    "openpcdet_head",
    "openpcdet_lidar",
    "stage1_schedule",
    "stage2_schedule",
    "transfusion_l_paper",
    "transfusion_l_small",
]
