"""Named configs: the paper's settings and CPU-sized ones.

``bevfusion_paper`` / ``dgfusion_paper`` carry every number of the paper's
Implementation section; ``*_small`` are sized so that a training step on 2 CPU
cores takes about a second.

The paper trains in two stages (OpenPCDet's BEVFusion recipe): stage 1 trains the
LiDAR-only ``transfusion_l_*`` (one-cycle, GT-sampling), stage 2 starts
``bevfusion_*`` and ``dgfusion_*`` from its checkpoint (``dgfusion train --init-from``)
with the short fine-tuning schedule. The shared parts have the same sizes in all
three, so the stage-1 weights load key for key.

:func:`load_config` takes a name or a YAML file (which may start from a name).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from dgfusion.config.detector import DetectorConfig
from dgfusion.config.schema import load_yaml
from dgfusion.data.config import DataConfig, GTSamplingConfig, VoxelConfig
from dgfusion.engine.config import TrainConfig
from dgfusion.models.config import (
    BevBackboneConfig,
    CameraEncoderConfig,
    FuserConfig,
    HeadConfig,
    LidarEncoderConfig,
)
from dgfusion.models.dgfusion.config import DGFusionConfig


def openpcdet_lidar() -> LidarEncoderConfig:
    """OpenPCDet's ``MeanVFE`` + ``VoxelResBackBone8x`` + ``HeightCompression`` (TransFusion-L and
    BEVFusion): 5 input features, stages of 16-32-64-128 channels with two residual blocks each,
    ``C_L = 128 * 2 = 256``."""
    return LidarEncoderConfig(
        type="voxelres",
        in_channels=5,
        out_channels=256,
        output_stride=8,
        encoder_channels=((16, 16), (32, 32, 32), (64, 64, 64), (128, 128, 128)),
        encoder_z_paddings=(1, 1, 0),
        base_channels=16,
    )


def openpcdet_bev_backbone() -> BevBackboneConfig:
    """OpenPCDet's ``BaseBEVBackbone`` of TransFusion-L / BEVFusion: SECOND ``[5, 5]`` / ``[128, 256]``,
    up-sampling to ``[256, 256]`` with a 1x1 conv at stride 1 (``USE_CONV_FOR_NO_STRIDE``)."""
    return BevBackboneConfig(
        layer_nums=(5, 5),
        layer_strides=(1, 2),
        num_filters=(128, 256),
        upsample_strides=(1, 2),
        num_upsample_filters=(256, 256),
        use_conv_for_no_stride=True,
    )


def openpcdet_head() -> HeadConfig:
    """OpenPCDet's ``TransFusionHead``: 200 proposals, 128 channels, 8 heads, FFN 256, max-pool NMS
    of kernel 3 without padding (border cells never become queries), no score threshold."""
    return HeadConfig(num_proposals=200, hidden_channels=128, num_heads=8, ffn_channels=256, nms_suppress_border=True)


def bevfusion_paper() -> DetectorConfig:
    """The paper's Implementation section as OpenPCDet's nuScenes BEVFusion, layer for layer
    (``tools/cfgs/nuscenes_models/bevfusion.yaml``; its checkpoints load through
    ``dgfusion convert-checkpoint --from openpcdet``).

    LiDAR: voxel ``[0.075, 0.075, 0.2]`` m in ``[-54, -54, -5, 54, 54, 3]``, 10 points
    per voxel, 120k / 160k voxels, 10 sweeps, :func:`openpcdet_lidar` (stride 8,
    ``C_L = 256``). Camera: our mmdetection-layout Swin-T (``out_indices`` 1-3, drop path
    0.2), 256 x 704 images, GeneralizedLSSFPN 256, DepthLSS with depth ``[1, 60, 0.5]`` m,
    x/y ``[-54, 54, 0.3]``, z ``[-10, 10, 20]``, downsample 2 (0.6 m = 0.075 x 8 cells,
    180 x 180), ``C_C = 80``. ConvFuser 336 -> 256, :func:`openpcdet_bev_backbone`,
    :func:`openpcdet_head`.
    """
    cfg = DetectorConfig(name="bevfusion_paper")
    cfg.voxel = VoxelConfig(
        point_cloud_range=(-54.0, -54.0, -5.0, 54.0, 54.0, 3.0),
        voxel_size=(0.075, 0.075, 0.2),
        max_points_per_voxel=10,
        max_voxels_train=120000,
        max_voxels_eval=160000,
    )
    cfg.data = DataConfig(num_sweeps=10, image_size=(256, 704))
    cfg.lidar = openpcdet_lidar()
    cfg.camera = CameraEncoderConfig(
        backbone="swin_t",
        backbone_kwargs={"drop_path_rate": 0.2},
        out_indices=(1, 2, 3),
        fpn_channels=256,
        feature_stride=8,
        out_channels=80,
        depth_bins=(1.0, 60.0, 0.5),
        xbound=(-54.0, 54.0, 0.3),
        ybound=(-54.0, 54.0, 0.3),
        zbound=(-10.0, 10.0, 20.0),
        downsample=2,
        use_depth_hints=True,
        layout="openpcdet",
    )
    cfg.fuser = FuserConfig(out_channels=256)
    cfg.backbone = openpcdet_bev_backbone()
    cfg.head = openpcdet_head()
    cfg.data.augment.image_test_resize = 0.48  # BEVFusion's / OpenPCDet's RESIZE_LIM_TEST
    cfg.train = stage2_schedule()
    return cfg


# OpenPCDet's MOMS: Adam's beta1 cycles between these over both stages' schedules.
OPENPCDET_MOMS = (0.9, 0.8052631)


def stage1_schedule() -> TrainConfig:
    """Stage 1 (TransFusion-L), OpenPCDet ``transfusion_lidar.yaml``: 20 epochs, ``adam_onecycle``
    with lr 1e-3, div factor 10, pct_start 0.4, beta1 0.9 <-> 0.8052631, weight decay 0.01,
    gradient clipping 35, batch 4 per GPU (8 GPUs)."""
    return TrainConfig(
        epochs=20, batch_size=4, lr=1.0e-3, weight_decay=0.01, schedule="onecycle", div_factor=10.0, pct_start=0.4,
        momentum_range=OPENPCDET_MOMS, grad_clip=35.0,
    )


def stage2_schedule() -> TrainConfig:
    """Stage 2 (BEVFusion, DGFusion from the stage-1 checkpoint), OpenPCDet ``bevfusion.yaml``:
    6 epochs, lr 1e-4, 500 linear warm-up steps from lr / 3, cosine to lr x 1e-3, weight
    decay 0.01, clipping 35, beta1 cycled as in stage 1 (its ``adam_cosineanneal`` does).

    Kept different: the cosine runs per step where OpenPCDet's moves once per epoch (the
    same curve, sampled finer, so a run shortened with ``max_steps`` still anneals); the
    warm-up starts at 0.33 (OpenPCDet 1/3, BEVFusion 0.33); batch 2 per GPU, the paper's 16 in
    total (OpenPCDet: 3 per GPU).
    """
    return TrainConfig(epochs=6, batch_size=2, lr=1.0e-4, weight_decay=0.01, warmup_steps=500, min_lr_ratio=1.0e-3,
                       momentum_range=OPENPCDET_MOMS, grad_clip=35.0)


def lidar_only(cfg: DetectorConfig, name: str) -> DetectorConfig:
    """``cfg`` without its camera branch and fuser: the TransFusion-L whose LiDAR encoder, BEV backbone
    and head are ``cfg``'s (the backbone reads ``F_L``, as wide as the fused map in our configs)."""
    if cfg.fuser is not None and cfg.fuser.out_channels != cfg.lidar.out_channels:
        raise ValueError(
            f"lidar_only: fuser.out_channels {cfg.fuser.out_channels} != lidar.out_channels {cfg.lidar.out_channels}; "
            "the BEV backbone's weights would not carry over between the stages"
        )
    cfg.name, cfg.camera, cfg.fuser, cfg.dgfusion = name, None, None, None
    return cfg


def transfusion_l_paper() -> DetectorConfig:
    """Stage 1: TransFusion-L with ``bevfusion_paper``'s LiDAR encoder, BEV backbone and head, the
    stage-1 schedule and OpenPCDet's nuScenes GT-sampling (per-class sample groups, at least 5
    points per object, off for the last 5 epochs)."""
    cfg = lidar_only(bevfusion_paper(), "transfusion_l_paper")
    cfg.train = stage1_schedule()
    cfg.data.gt_sampling = GTSamplingConfig(enabled=True, fade_epochs=5)
    return cfg


def transfusion_l_small() -> DetectorConfig:
    """Stage 1 on a CPU: TransFusion-L with ``bevfusion_small``'s LiDAR side, the stage-1 schedule
    at batch 2, GT-sampling with OpenPCDet's groups and filters but a fade of 1 epoch (short
    runs have few epochs; 5 would leave none with GT-sampling)."""
    cfg = lidar_only(bevfusion_small(), "transfusion_l_small")
    cfg.train = stage1_schedule()
    cfg.train.batch_size = 2
    cfg.data.gt_sampling = GTSamplingConfig(enabled=True, fade_epochs=1)
    return cfg


def bevfusion_small() -> DetectorConfig:
    """CPU-sized BEVFusion: pillars of 0.8 m in ``[-51.2, 51.2]`` (128 x 128 BEV), 3 sweeps, a narrow
    ResNet-10-T (widths 16-128) on 64 x 176 images (the synthetic 96 x 176 cameras resized and
    bottom-cropped), LSS with 1 m depth bins pooled directly on the 0.8 m grid, 32-channel maps,
    96 proposals, queries matched to GT in line with how they decode (``head.heatmap_cost_weight``);
    BatchNorm momentum 0.1 so that short runs evaluate well."""
    cfg = DetectorConfig(name="bevfusion_small")
    cfg.voxel = VoxelConfig(
        point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
        voxel_size=(0.8, 0.8, 8.0),
        max_points_per_voxel=32,
        max_voxels_train=12000,
        max_voxels_eval=16384,
    )
    cfg.data = DataConfig(num_sweeps=3, image_size=(64, 176))
    cfg.lidar = LidarEncoderConfig(
        type="pillars", in_channels=5, out_channels=32, output_stride=1, pfn_channels=32, norm_momentum=0.1
    )
    cfg.camera = CameraEncoderConfig(
        backbone="resnet10t",
        backbone_kwargs={"channels": [16, 32, 64, 128], "stem_width": 16},
        out_indices=(2, 3, 4),
        fpn_channels=32,
        feature_stride=8,
        out_channels=32,
        depth_bins=(1.0, 60.0, 1.0),
        xbound=(-51.2, 51.2, 0.8),
        ybound=(-51.2, 51.2, 0.8),
        zbound=(-10.0, 10.0, 20.0),
        downsample=1,
        use_depth_hints=False,
    )
    cfg.fuser = FuserConfig(out_channels=32)
    cfg.backbone = BevBackboneConfig(
        layer_nums=(2, 2),
        layer_strides=(1, 2),
        num_filters=(32, 64),
        upsample_strides=(1, 2),
        num_upsample_filters=(32, 32),
        norm_momentum=0.1,
    )
    # No dropout: on CPU, dropout on the (queries x H W) cross-attention weights costs as much as the attention.
    # heatmap_cost_weight: a query decodes as its heatmap class times its heatmap score, and the assigner
    # now prefers such queries; without it one-sample overfits locked into swapped or off-peak targets.
    cfg.head = HeadConfig(
        num_proposals=96, hidden_channels=32, num_heads=4, ffn_channels=64, head_conv=32, dropout=0.0, heatmap_cost_weight=1.0
    )
    return cfg


def dgfusion_paper() -> DetectorConfig:
    """``bevfusion_paper`` plus the paper's DGFusion settings: gamma 0.7, eta 0.7, grouping
    strategy (b), centre + boundary mid-point key samples, loss weights
    ``(0.99, 1e-4, 1e-4, 1e-2)``, CenterPoint proposal heads (64 channels)."""
    cfg = bevfusion_paper()
    cfg.name = "dgfusion_paper"
    cfg.dgfusion = DGFusionConfig(
        gamma=0.7, eta=0.7, grouping="cbgs", key_samples="center_midpoints", loss_weights=(0.99, 1.0e-4, 1.0e-4, 1.0e-2)
    )
    return cfg


def dgfusion_small() -> DetectorConfig:
    """``bevfusion_small`` plus DGFusion with the paper's thresholds and losses and CPU-sized
    proposal heads: a 1x1 shared conv to 8 channels (CenterPoint: 3x3 to 64), one 3x3 conv
    per branch (CenterPoint: two), 20 boxes per task, to keep the instance modules' CPU
    overhead small (``benchmarks/bench_model.py`` measures it).

    With gamma 0.7 the untrained heads (scores near 0.1) give no proposals early in
    training, so EIP is empty and ``L_Cos`` uses its historical maximum, as the paper
    reports; lower ``dgfusion.gamma`` to see pairs from the first steps.
    """
    cfg = bevfusion_small()
    cfg.name = "dgfusion_small"
    cfg.dgfusion = DGFusionConfig(
        gamma=0.7, eta=0.7, proposal_channels=8, proposal_shared_kernel=1, proposal_head_convs=1, proposals_per_task=20
    )
    return cfg


NAMED_CONFIGS: dict[str, Callable[[], DetectorConfig]] = {
    "transfusion_l_paper": transfusion_l_paper,
    "transfusion_l_small": transfusion_l_small,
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


def load_config(name_or_path: str | Path) -> DetectorConfig:
    """A named config (``bevfusion_small``, ``dgfusion_paper``, ...) or a YAML file.

    A YAML file may start from a named config with ``base: NAME`` and override
    any nested key.
    """
    text = str(name_or_path)
    if text in NAMED_CONFIGS:
        return get_config(text)
    path = Path(text)
    if not path.is_file():
        raise FileNotFoundError(
            f"config: {text!r} is neither a named config ({', '.join(NAMED_CONFIGS)}) nor a YAML file"
        )
    return load_yaml(DetectorConfig, path, get_config)
