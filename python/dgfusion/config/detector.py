"""The detector config: one dataclass tree per detector, gathering the stage configs.

Each stage's dataclass lives with its stage (``data.config``, ``models.config``,
``models.dgfusion.config``, ``engine.config``); this module sits above them all, and
the engine and tools import it. The models take :attr:`DetectorConfig.model`, the
:class:`~dgfusion.models.config.ModelConfig` view of the parts they are built from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dgfusion.data.config import DataConfig, VoxelConfig
from dgfusion.engine.config import TrainConfig
from dgfusion.models.config import (
    BevBackboneConfig,
    CameraEncoderConfig,
    FuserConfig,
    HeadConfig,
    LidarEncoderConfig,
    ModelConfig,
    check_model_config,
)
from dgfusion.models.dgfusion.config import DGFusionConfig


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

    @property
    def model(self) -> ModelConfig:
        """The parts the detector's modules are built from; it shares this config's stage
        objects (editing ``cfg.model.head`` edits ``cfg.head``)."""
        return ModelConfig(
            point_cloud_range=self.voxel.point_cloud_range,
            voxel_size=self.voxel.voxel_size,
            image_size=tuple(self.data.image_size),
            lidar=self.lidar,
            camera=self.camera,
            fuser=self.fuser,
            backbone=self.backbone,
            head=self.head,
            dgfusion=self.dgfusion,
        )


def check_detector_config(cfg: DetectorConfig) -> None:
    """Raises ``ValueError`` naming the keys of a semantically inconsistent detector.

    The stages meet in the model (the voxel grid, the image size and every module's
    widths and grids), so the whole-detector checks are :func:`check_model_config` on
    ``cfg.model``; each detector runs them again when it is built.
    """
    check_model_config(cfg.model)
