"""LiDAR point files: one scan, and a keyframe's multi-sweep cloud (read by the dataset and the GT database)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from dgfusion.data import augment

POINT_DIM = 5  # nuScenes .pcd.bin: x, y, z, intensity, ring (float32)

def read_scan(path: Path, where: str = "") -> np.ndarray:
    """A ``.pcd.bin`` file -> ``(N, 5)`` float32; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"LiDAR file {path} does not exist{where}")
    size = path.stat().st_size  # np.fromfile would drop a trailing partial float unseen
    if size % (4 * POINT_DIM):
        raise ValueError(
            f"LiDAR file {path} holds {size} bytes, not a whole number of {POINT_DIM}-float points (truncated?){where}"
        )
    return np.fromfile(path, dtype=np.float32).reshape(-1, POINT_DIM)


def remove_close(points: np.ndarray, radius: float) -> np.ndarray:
    """Drops points with ``|x| < radius and |y| < radius`` (the ego vehicle, in the scan's own frame)."""
    if radius <= 0:
        return points
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def load_points(info: dict, data_root: Path, num_sweeps: int, close_radius: float, rng: np.random.Generator | None):
    """Multi-sweep cloud ``(N, 5)`` float32 ``x, y, z, intensity, time_lag`` and the number of sweeps used."""
    where = f" (sample {info['token']})"
    path = data_root / info["lidar_path"]
    key = read_scan(path, where)
    if key.shape[0] == 0:
        raise ValueError(f"LiDAR file {path} is an empty scan{where}")
    key = remove_close(key, close_radius).copy()
    key[:, 4] = 0.0
    sweeps = info["sweeps"]
    wanted = max(0, num_sweeps - 1)
    if rng is None or len(sweeps) <= wanted:
        chosen = list(range(min(wanted, len(sweeps))))
    else:
        chosen = sorted(rng.choice(len(sweeps), wanted, replace=False).tolist())
    clouds, used = [key], 0
    for k in chosen:
        sweep = sweeps[k]
        pts = read_scan(data_root / sweep["path"], where)
        if pts.shape[0] == 0:
            warnings.warn(f"skipping empty LiDAR sweep {data_root / sweep['path']}{where}", stacklevel=2)
            continue
        pts = augment.transform_points(remove_close(pts, close_radius), sweep["sensor2lidar"])
        pts[:, 4] = sweep["time_lag"]
        clouds.append(pts)
        used += 1
    return np.concatenate(clouds).astype(np.float32), used
