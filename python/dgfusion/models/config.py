"""Configs of the detector's model stages: encoders, fuser, BEV backbone, TransFusion head,
and :class:`ModelConfig`, the parts one detector is built from.

Defaults are BEVFusion's published nuScenes settings (``configs/nuscenes/det/
transfusion/secfpn/camera+lidar/swint_v0p075``); :mod:`dgfusion.config.presets` holds the
named paper / CPU-sized variants. :func:`check_model_config` rejects semantically
inconsistent combinations (for example a camera BEV grid that does not coincide with
the LiDAR grid) with a message naming the keys.

The small facts these checks need about the modules (the Swin variants we build,
the voxel encoder's compressed height) live here, and the model code imports them
from here: configs import no model code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from dgfusion.checks import fields_at_least
from dgfusion.conventions import BevGrid
from dgfusion.models.dgfusion.config import DGFusionConfig


@dataclass(frozen=True)
class SwinSpec:
    """Architecture of a Swin variant (mmdetection's argument names), see :mod:`dgfusion.models.camera.swin`."""

    embed_dims: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = 7
    mlp_ratio: int = 4
    patch_size: int = 4


#: Our own backbones, by ``camera.backbone`` name.
OWN_BACKBONES: dict[str, SwinSpec] = {"swin_t": SwinSpec()}


def _down(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


def compressed_height(depth: int, z_paddings) -> int:
    """z size after the voxel encoder's stride-2 stage convs (kernel 3, ``z_paddings``) and its
    (3, 1, 1)/2 output conv (:mod:`dgfusion.models.lidar.voxelnet`)."""
    for p in z_paddings:
        depth = _down(depth, 3, 2, p)
    return _down(depth, 3, 2, 0)


@dataclass
class LidarEncoderConfig:
    """``voxelnet`` / ``voxelres`` (sparse 3D, spconv) or ``pillars`` (dense, CPU-friendly), giving ``F_L``.

    ``voxelnet``: mean VFE + sparse residual encoder (stride 8 in x/y), height
    compression; ``out_channels`` must equal ``encoder_channels[-1][-1]`` times the
    compressed height (2 for 41 z-voxels). ``voxelres``: the same parts in OpenPCDet's
    ``VoxelResBackBone8x`` order (every stage after the first opens with its stride-2
    conv; see :mod:`dgfusion.models.lidar.voxelres` for how ``encoder_channels`` reads
    there). ``pillars``: PointPillars feature net
    (``pfn_channels``), scatter, then ``log2(output_stride)`` stride-2 convs and a
    3x3 conv to ``out_channels``.
    """

    type: Literal["voxelnet", "voxelres", "pillars"] = "pillars"
    in_channels: int = 5  # x, y, z, intensity, time lag
    out_channels: int = 256  # C_L
    output_stride: int = 8
    # voxelnet (BEVFusion SparseEncoder)
    encoder_channels: tuple[tuple[int, ...], ...] = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128))
    encoder_z_paddings: tuple[int, ...] = (1, 1, 0)  # z padding of the three stride-2 sparse convs
    base_channels: int = 16
    # pillars
    pfn_channels: int = 64
    # BatchNorm momentum (OpenPCDet / mmdetection3d: 0.01); short CPU runs want 0.1 so that the
    # running statistics used in eval mode catch up within a few hundred steps.
    norm_momentum: float = 0.01

    def __post_init__(self) -> None:
        fields_at_least(self, "lidar", ("in_channels", "out_channels", "output_stride", "base_channels", "pfn_channels"))


@dataclass
class CameraEncoderConfig:
    """timm backbone + FPN + LSS depth view transform, giving ``F_C`` on the LiDAR grid.

    ``xbound``/``ybound``/``zbound``/``depth_bins`` are ``(min, max, step)`` in metres;
    the LSS grid is pooled at ``xbound[2]`` and then downsampled by ``downsample``,
    so ``xbound[2] * downsample`` must equal the LiDAR BEV cell.

    ``backbone``: a timm model name, or ``"swin_t"``, our Swin-T in the layout of
    mmdetection / OpenPCDet (:mod:`dgfusion.models.camera.swin`), which loads both
    mmdetection (``backbone.``-prefixed) and timm weight files from ``pretrained_path``.
    ``layout = "openpcdet"`` builds the neck and view transform as OpenPCDet's BEVFusion:
    ``GeneralizedLSSFPN`` (concatenating, bilinear top-down path) instead of our FPN,
    depth-net convs with biases taking ``[depth features, image features]``, and BEV
    cells cast toward zero (``.long()``), so that frustum points up to one cell below
    each lower bound pool into the first cell.
    """

    backbone: str = "resnet18"
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)  # extra timm.create_model kwargs
    out_indices: tuple[int, ...] = (2, 3, 4)
    pretrained_path: str | None = None
    fpn_channels: int = 256
    feature_stride: int = 8  # stride of the image feature the view transform lifts
    out_channels: int = 80  # C_C
    depth_bins: tuple[float, float, float] = (1.0, 60.0, 0.5)
    xbound: tuple[float, float, float] = (-54.0, 54.0, 0.3)
    ybound: tuple[float, float, float] = (-54.0, 54.0, 0.3)
    zbound: tuple[float, float, float] = (-10.0, 10.0, 20.0)
    downsample: int = 2
    use_depth_hints: bool = False
    layout: Literal["dgfusion", "openpcdet"] = "dgfusion"

    def __post_init__(self) -> None:
        if self.layout not in ("dgfusion", "openpcdet"):
            raise ValueError(f"config: camera.layout must be 'dgfusion' or 'openpcdet', got {self.layout!r}")
        fields_at_least(self, "camera", ("fpn_channels", "feature_stride", "out_channels", "downsample"))
        fields_at_least(self, "camera", ("out_indices",), low=0)
        check_backbone_name(self.backbone)


def check_backbone_name(name: str) -> None:
    """``camera.backbone`` must be ours (``swin_t``) or a timm model; the error suggests the closest names."""
    import timm  # the detector needs it anyway; imported here so that a typo fails at config load

    if name not in OWN_BACKBONES and not timm.is_model(name):
        import difflib

        close = difflib.get_close_matches(name, timm.list_models(), n=5)
        hint = f"; closest: {', '.join(close)}" if close else ""
        raise ValueError(f"config: camera.backbone: unknown timm backbone {name!r}{hint}")


@dataclass
class FuserConfig:
    """ConvFuser: concat, 3x3 conv, BN, ReLU."""

    out_channels: int = 256

    def __post_init__(self) -> None:
        fields_at_least(self, "fuser", ("out_channels",))


@dataclass
class BevBackboneConfig:
    """SECOND backbone + SECONDFPN neck on the fused BEV map.

    ``use_conv_for_no_stride``: a stride-1 up-sampling block is a 1x1 ``Conv2d``
    instead of a 1x1 ``ConvTranspose2d`` (OpenPCDet's ``USE_CONV_FOR_NO_STRIDE``; the
    same function, a transposed weight layout).
    """

    layer_nums: tuple[int, ...] = (5, 5)
    layer_strides: tuple[int, ...] = (1, 2)
    num_filters: tuple[int, ...] = (128, 256)
    upsample_strides: tuple[int, ...] = (1, 2)
    num_upsample_filters: tuple[int, ...] = (256, 256)
    use_conv_for_no_stride: bool = False
    norm_momentum: float = 0.01  # BatchNorm momentum, see LidarEncoderConfig.norm_momentum

    def __post_init__(self) -> None:
        fields_at_least(self, "backbone", ("layer_nums",), low=0)
        fields_at_least(self, "backbone", ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"))


@dataclass
class HeadConfig:
    """TransFusion head (one decoder layer), its assigner, losses and decoding."""

    num_proposals: int = 200
    hidden_channels: int = 128
    num_heads: int = 8
    ffn_channels: int = 256
    head_conv: int = 64  # hidden width of the FFN prediction branches
    dropout: float = 0.1
    nms_kernel_size: int = 3
    nms_exempt_labels: tuple[int, ...] = (8, 9)  # pedestrian, traffic_cone: no max-pool suppression
    # OpenPCDet / BEVFusion max-pool without padding: cells within nms_kernel_size // 2 of the
    # map border never become queries (except for nms_exempt_labels).
    nms_suppress_border: bool = False
    score_threshold: float = 0.0
    post_center_range: tuple[float, float, float, float, float, float] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    # targets
    gaussian_overlap: float = 0.1
    min_radius: int = 2
    # code order: cx, cy, z, log dx, log dy, log dz, sin, cos, vx, vy
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
    # Hungarian assigner costs
    cls_cost_weight: float = 0.15
    reg_cost_weight: float = 0.25
    iou_cost_weight: float = 0.25
    # Ours (TransFusion: 0): w (1 - the query's heatmap score, 0 for a GT of another class), see hungarian_assign.
    heatmap_cost_weight: float = 0.0
    # losses
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    loss_cls_weight: float = 1.0
    loss_bbox_weight: float = 0.25
    loss_heatmap_weight: float = 1.0

    def __post_init__(self) -> None:
        fields_at_least(self, "head", ("hidden_channels", "num_heads", "ffn_channels", "head_conv"))
        if not self.heatmap_cost_weight >= 0:
            raise ValueError(f"config: head.heatmap_cost_weight must be >= 0, got {self.heatmap_cost_weight}")
        if self.nms_kernel_size < 1 or self.nms_kernel_size % 2 == 0:
            raise ValueError(f"config: head.nms_kernel_size must be odd and >= 1 (1: no suppression), got {self.nms_kernel_size}")


@dataclass
class ModelConfig:
    """What one detector is built from: TransFusion-L when ``camera`` and ``fuser`` are None,
    BEVFusion when ``dgfusion`` is None, DGFusion otherwise.

    ``point_cloud_range`` / ``voxel_size`` are the voxel grid the LiDAR encoder reads and
    ``image_size`` the ``(H, W)`` camera input (the data stage's ``voxel`` and
    ``data.image_size``). A ``DetectorConfig``'s ``model`` is this view of its parts; the
    errors of :func:`check_model_config` name the keys as a detector config spells them.
    """

    point_cloud_range: tuple[float, float, float, float, float, float]
    voxel_size: tuple[float, float, float]
    image_size: tuple[int, int]
    lidar: LidarEncoderConfig
    camera: CameraEncoderConfig | None
    fuser: FuserConfig | None
    backbone: BevBackboneConfig
    head: HeadConfig
    dgfusion: DGFusionConfig | None = None


def lidar_bev_grid(cfg: ModelConfig) -> BevGrid:
    """The BEV grid of ``F_L`` (and of ``F_C``, the fused map and the head)."""
    return BevGrid.from_range(cfg.point_cloud_range, cfg.voxel_size[0], cfg.lidar.output_stride)


def camera_bev_grid(camera: CameraEncoderConfig) -> BevGrid:
    """The BEV grid of ``F_C`` implied by the LSS bounds and ``downsample``."""
    return BevGrid(
        camera.xbound[0], camera.ybound[0], camera.xbound[1], camera.ybound[1], camera.xbound[2] * camera.downsample
    )


def as_model_config(cfg) -> ModelConfig:
    """``cfg`` itself, or the ``model`` of a whole detector config (what the detectors took before
    they took only their parts); anything else is a ``TypeError``."""
    model = cfg if isinstance(cfg, ModelConfig) else getattr(cfg, "model", None)
    if not isinstance(model, ModelConfig):
        raise TypeError(f"expected a ModelConfig (a DetectorConfig's .model), got {type(cfg).__name__}")
    return model


def check_model_config(cfg: ModelConfig) -> None:
    """Raises ``ValueError`` naming the keys of a semantically inconsistent detector (the
    detector config's keys), ``TypeError`` when ``cfg`` is not a :class:`ModelConfig`."""
    if not isinstance(cfg, ModelConfig):
        raise TypeError(f"expected a ModelConfig (a DetectorConfig's .model), got {type(cfg).__name__}")
    lidar, camera = cfg.lidar, cfg.camera
    pcr, vs = cfg.point_cloud_range, cfg.voxel_size
    for axis in range(3):
        extent = pcr[axis + 3] - pcr[axis]
        if extent <= 0 or vs[axis] <= 0:
            raise ValueError(f"config: voxel.point_cloud_range / voxel.voxel_size axis {axis} is empty or non-positive")
        if abs(extent / vs[axis] - round(extent / vs[axis])) > 1e-4:
            raise ValueError(
                f"config: voxel.point_cloud_range extent {extent} along axis {axis} is not a multiple of "
                f"voxel.voxel_size[{axis}] = {vs[axis]}"
            )
    if abs(vs[0] - vs[1]) > 1e-9:
        raise ValueError(f"config: voxel.voxel_size x and y must be equal (square BEV cells), got {vs[0]} and {vs[1]}")
    stride = lidar.output_stride
    if stride < 1 or stride & (stride - 1):
        raise ValueError(f"config: lidar.output_stride must be a power of two, got {stride}")
    nx = round((pcr[3] - pcr[0]) / vs[0])
    if nx % stride or round((pcr[4] - pcr[1]) / vs[1]) % stride:
        raise ValueError(f"config: voxel grid {nx} cells is not divisible by lidar.output_stride = {stride}")
    if lidar.type == "pillars" and round((pcr[5] - pcr[2]) / vs[2]) != 1:
        raise ValueError(
            "config: lidar.type 'pillars' needs one voxel in z: voxel.voxel_size[2] must equal the z extent of "
            f"voxel.point_cloud_range ({pcr[5] - pcr[2]}), got {vs[2]}"
        )
    if lidar.type in ("voxelnet", "voxelres"):
        encoder_stride = 2 ** (len(lidar.encoder_channels) - 1)
        if stride != encoder_stride:
            raise ValueError(
                f"config: lidar.type {lidar.type!r} with {len(lidar.encoder_channels)} lidar.encoder_channels stages has "
                f"stride {encoder_stride}, got lidar.output_stride = {stride}"
            )
        if len(lidar.encoder_z_paddings) != len(lidar.encoder_channels) - 1:
            raise ValueError("config: lidar.encoder_z_paddings needs one value per stride-2 stage (len(encoder_channels) - 1)")
        depth = compressed_height(round((pcr[5] - pcr[2]) / vs[2]) + 1, lidar.encoder_z_paddings)
        expected = lidar.encoder_channels[-1][-1] * depth
        if lidar.out_channels != expected:
            raise ValueError(
                f"config: lidar.out_channels must be encoder_channels[-1][-1] * compressed height = {expected} "
                f"for this voxel grid, got {lidar.out_channels}"
            )
    lg = lidar_bev_grid(cfg)
    if camera is not None:
        _check_camera(cfg, lg)
    elif cfg.fuser is not None or cfg.dgfusion is not None:
        raise ValueError(
            "config: camera is null (a LiDAR-only detector), so fuser and dgfusion must be null too, got "
            f"fuser={cfg.fuser!r}, dgfusion={'set' if cfg.dgfusion is not None else None}"
        )
    _check_backbone_and_head(cfg, lg)


def _check_camera(cfg: ModelConfig, lg: BevGrid) -> None:
    """The camera branch's grid, image size and depth bins against the LiDAR side."""
    camera = cfg.camera
    if cfg.fuser is None:
        raise ValueError("config: fuser is null but camera is set (BEVFusion needs its ConvFuser; a LiDAR-only detector has camera: null too)")
    cg = camera_bev_grid(camera)
    if any(abs(a - b) > 1e-6 for a, b in zip((lg.x_min, lg.y_min, lg.x_max, lg.y_max, lg.cell), (cg.x_min, cg.y_min, cg.x_max, cg.y_max, cg.cell))):
        raise ValueError(
            "config: the camera BEV grid (camera.xbound, camera.ybound, camera.downsample) "
            f"{cg} does not coincide with the LiDAR BEV grid (voxel.point_cloud_range, voxel.voxel_size, "
            f"lidar.output_stride) {lg}"
        )
    h_img, w_img = cfg.image_size
    fs = camera.feature_stride
    if h_img % fs or w_img % fs:
        raise ValueError(f"config: data.image_size {tuple(cfg.image_size)} is not divisible by camera.feature_stride = {fs}")
    if camera.use_depth_hints and (fs % 4 or fs < 4):
        raise ValueError(f"config: camera.use_depth_hints needs camera.feature_stride a multiple of 4, got {fs}")
    if not (camera.depth_bins[1] > camera.depth_bins[0] > 0 and camera.depth_bins[2] > 0):
        raise ValueError(f"config: camera.depth_bins must be (min > 0, max > min, step > 0), got {camera.depth_bins}")


def _check_backbone_and_head(cfg: ModelConfig, lg: BevGrid) -> None:
    backbone, head = cfg.backbone, cfg.head
    n = len(backbone.layer_nums)
    for key in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
        if len(getattr(backbone, key)) != n:
            raise ValueError(f"config: backbone.{key} needs {n} values (one per backbone.layer_nums), got {len(getattr(backbone, key))}")
    total = 1
    for s, u in zip(backbone.layer_strides, backbone.upsample_strides):
        total *= s
        if total != u:
            raise ValueError(
                f"config: backbone.upsample_strides must bring every stage back to stride 1 "
                f"(cumulative layer_strides {total}, upsample {u})"
            )
    if lg.height % total or lg.width % total:
        raise ValueError(f"config: BEV grid {lg.height}x{lg.width} not divisible by the backbone stride {total}")
    if head.hidden_channels % head.num_heads:
        raise ValueError(f"config: head.hidden_channels {head.hidden_channels} not divisible by head.num_heads {head.num_heads}")
    if head.num_proposals < 1 or head.num_proposals > lg.height * lg.width:
        raise ValueError(f"config: head.num_proposals must be in [1, H*W = {lg.height * lg.width}], got {head.num_proposals}")
    if len(head.code_weights) != 10:
        raise ValueError(f"config: head.code_weights needs 10 values, got {len(head.code_weights)}")
