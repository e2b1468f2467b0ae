"""Type stubs of the compiled extension ``dgfusion._core`` (use the wrappers in ``dgfusion.ops``).

Arrays are C-contiguous numpy arrays of the dtype shown; the wrappers convert and validate.
Written by scripts/gen_core_stub.py from the bindings: edit those (or its type table), not this file.
"""

import numpy as np
import numpy.typing as npt

__version__: str

# --- LiDAR depth images ---

def points_to_depth_maps(
    points: npt.NDArray[np.float32], lidar2image: npt.NDArray[np.float32], image_size: list[int]
) -> npt.NDArray[np.float32]: ...
def _panic_probe(in_pool: bool) -> None:
    """Panics in Rust (on this thread or in the kernels' pool): raises ``RuntimeError`` (tests only)."""

# --- geometry (voxelisation, rotated IoU, NMS, thread pool) ---

def voxelize(
    points: npt.NDArray[np.float32],
    voxel_size: list[float],
    point_cloud_range: list[float],
    max_points_per_voxel: int,
    max_voxels: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.int32]]: ...
def dynamic_voxelize(
    points: npt.NDArray[np.float32], voxel_size: list[float], point_cloud_range: list[float]
) -> npt.NDArray[np.int32]: ...
def boxes_iou_bev(boxes_a: npt.NDArray[np.float32], boxes_b: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]: ...
def boxes_iou_3d(boxes_a: npt.NDArray[np.float32], boxes_b: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]: ...
def boxes_iou_bev_aligned(
    boxes_a: npt.NDArray[np.float32], boxes_b: npt.NDArray[np.float32]
) -> npt.NDArray[np.float32]: ...
def nms_bev(
    boxes: npt.NDArray[np.float32],
    scores: npt.NDArray[np.float32],
    iou_threshold: float,
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
) -> npt.NDArray[np.int64]: ...
def circle_nms(
    centers: npt.NDArray[np.float32],
    scores: npt.NDArray[np.float32],
    min_distance: float,
    post_max_size: int | None = None,
) -> npt.NDArray[np.int64]: ...
def set_num_threads(n: int) -> None: ...
def get_num_threads() -> int: ...

# --- SIMD path (see dgfusion.ops.simd) ---

def simd_path() -> str:
    """The path every kernel takes in this process."""

def simd_paths() -> list[str]:
    """The paths this CPU runs, slowest first."""

def simd_kernels() -> list[tuple[str, str | None]]:
    """``{site: path}`` of every dispatch site (``module.kernel``), the path it last ran, or ``None``."""

# --- instance (heatmap peaks, DIPM matching, four-neighbour scatter) ---

def heatmap_peaks(
    heat: npt.NDArray[np.float32], groups: list[int], kernel: int, k: int, min_logit: float
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(logits, channels, cells)``, each ``(len(groups), k')``."""

def bilinear_sample(
    bev: npt.NDArray[np.float32], channels_last: bool, rows: npt.NDArray[np.float64], cols: npt.NDArray[np.float64]
) -> npt.NDArray[np.float32]:
    """``(M, C)`` samples of ``bev`` (``(C, H, W)``, or ``(H, W, C)`` when ``channels_last``)."""

def match_instances(
    lidar_boxes: npt.NDArray[np.float32],
    camera_boxes: npt.NDArray[np.float32],
    lidar_features: npt.NDArray[np.float32],
    camera_features: npt.NDArray[np.float32],
    lidar_labels: npt.NDArray[np.int64],
    camera_labels: npt.NDArray[np.int64],
    iou_threshold: float,
    grouping: str | list[int],
) -> tuple[
    npt.NDArray[np.int64],
    npt.NDArray[np.float32],
    npt.NDArray[np.int64],
    npt.NDArray[np.float32],
    npt.NDArray[np.int64],
    npt.NDArray[np.float32],
]:
    """``(eip, eip_iou, c_hip, c_hip_similarity, l_hip, l_hip_similarity)``."""

def four_neighbour_cell_plan(
    rows: npt.NDArray[np.float64], cols: npt.NDArray[np.float64], height: int, width: int
) -> npt.NDArray[np.int64]: ...
def four_neighbour_scatter_f32(
    bev: npt.NDArray[np.float32],
    rows: npt.NDArray[np.float64],
    cols: npt.NDArray[np.float64],
    features: npt.NDArray[np.float32],
    weights: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]: ...
def four_neighbour_scatter_f64(
    bev: npt.NDArray[np.float64],
    rows: npt.NDArray[np.float64],
    cols: npt.NDArray[np.float64],
    features: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]: ...
def four_neighbour_scatter_backward_f32(
    grad_out: npt.NDArray[np.float32],
    rows: npt.NDArray[np.float64],
    cols: npt.NDArray[np.float64],
    features: npt.NDArray[np.float32],
    weights: npt.NDArray[np.float32],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
def four_neighbour_scatter_backward_f64(
    grad_out: npt.NDArray[np.float64],
    rows: npt.NDArray[np.float64],
    cols: npt.NDArray[np.float64],
    features: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
