"""Type stubs of the compiled extension ``dgfusion._core`` (use the wrappers in ``dgfusion.ops``).

Arrays are C-contiguous numpy arrays of the dtype shown; the wrappers convert and validate.
"""

import numpy as np
import numpy.typing as npt

__version__: str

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

# --- instance (DIPM matching, four-neighbour scatter) ---
