"""Poses, angles and camera matrices of the info records (numpy, float64)."""

from __future__ import annotations

import numpy as np


def pose_matrix(translation, rotation_wxyz) -> np.ndarray:
    """``(3,)`` translation and ``(4,)`` quaternion ``(w, x, y, z)`` -> ``(4, 4)`` float64."""
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(np.asarray(rotation_wxyz, dtype=np.float64)).rotation_matrix
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def wrap_angle(angle):
    """Wraps radians to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def pad_intrinsics(intrinsics) -> np.ndarray:
    """``(3, 3)`` camera matrix -> ``(4, 4)`` float64 with ``[3, 3] = 1``."""
    k = np.eye(4)
    k[:3, :3] = np.asarray(intrinsics, dtype=np.float64)
    return k


def lidar_to_image(intrinsics, camera2lidar) -> np.ndarray:
    """``K_4x4 @ inv(camera2lidar)``: LiDAR ``(x, y, z, 1)`` -> ``(u d, v d, d, 1)``."""
    return pad_intrinsics(intrinsics) @ np.linalg.inv(np.asarray(camera2lidar, dtype=np.float64))
