"""The data stage: info records, readers of other projects' info files, the torch
dataset, augmentations and training-set sampling.

Where records come from: :mod:`~dgfusion.data.readers` (one module per source; the
devkit, mmdetection3d, legacy, OpenPCDet and our own files), :mod:`~dgfusion.data.records`
(their schema, checked once as they are read), :mod:`~dgfusion.data.infos` (creating,
saving and loading info files), :mod:`~dgfusion.data.nuscenes_splits` (nuScenes versions
and split names), :mod:`~dgfusion.data.synthetic` (the synthetic dataset generator).

Heavy dependencies (the devkit, the Rust ops) load only when used.
"""

from dgfusion.data.augment import lidar_augmentation, project_points, transform_boxes, transform_points
from dgfusion.data.config import AugmentConfig, DataConfig, VoxelConfig
from dgfusion.data.dataset import NuScenesDataset, load_points
from dgfusion.data.infos import create_infos, save_infos
from dgfusion.data.readers import load_infos, read_legacy_infos, read_mmdet3d_infos, read_openpcdet_infos, sample_info
from dgfusion.data.records import validate_record, validate_records
from dgfusion.data.sampling import cbgs_indices, subset_indices

__all__ = [
    "AugmentConfig",
    "DataConfig",
    "NuScenesDataset",
    "VoxelConfig",
    "cbgs_indices",
    "create_infos",
    "lidar_augmentation",
    "load_infos",
    "load_points",
    "project_points",
    "read_legacy_infos",
    "read_mmdet3d_infos",
    "read_openpcdet_infos",
    "sample_info",
    "save_infos",
    "subset_indices",
    "transform_boxes",
    "transform_points",
    "validate_record",
    "validate_records",
]
