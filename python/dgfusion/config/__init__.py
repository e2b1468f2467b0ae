"""Typed configs: the schema machinery, the detector config and the named presets.

- :mod:`dgfusion.config.schema`: dataclass <-> dict / YAML, strict types, overrides,
  ``base:`` inheritance. Imports nothing from dgfusion.
- :mod:`dgfusion.config.detector`: :class:`DetectorConfig` over the stage configs (which
  live with their stage and import none of this package) and its whole-detector checks.
- :mod:`dgfusion.config.presets`: the named configs and :func:`load_config`.

Every name is re-exported here (``from dgfusion.config import load_config, DetectorConfig``),
with the stage configs a detector config holds.
"""

from dgfusion.config.detector import DetectorConfig, check_detector_config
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
from dgfusion.config.schema import from_dict, load_yaml, merge, save_config, to_dict
from dgfusion.data.config import AugmentConfig, DataConfig, GTSamplingConfig, VoxelConfig
from dgfusion.engine.config import TrainConfig
from dgfusion.models.config import (
    BevBackboneConfig,
    CameraEncoderConfig,
    FuserConfig,
    HeadConfig,
    LidarEncoderConfig,
    ModelConfig,
)
from dgfusion.models.dgfusion.config import DGFusionConfig

__all__ = [
    "NAMED_CONFIGS",
    "OPENPCDET_MOMS",
    "AugmentConfig",
    "BevBackboneConfig",
    "CameraEncoderConfig",
    "DGFusionConfig",
    "DataConfig",
    "DetectorConfig",
    "FuserConfig",
    "GTSamplingConfig",
    "HeadConfig",
    "LidarEncoderConfig",
    "ModelConfig",
    "TrainConfig",
    "VoxelConfig",
    "bevfusion_paper",
    "bevfusion_small",
    "check_detector_config",
    "dgfusion_paper",
    "dgfusion_small",
    "from_dict",
    "get_config",
    "lidar_only",
    "load_config",
    "load_yaml",
    "merge",
    "openpcdet_bev_backbone",
    "openpcdet_head",
    "openpcdet_lidar",
    "save_config",
    "stage1_schedule",
    "stage2_schedule",
    "to_dict",
    "transfusion_l_paper",
    "transfusion_l_small",
]
