"""The nuScenes tables of the synthetic dataset: constants, sensor rigs, row builders.

Rows follow the nuScenes schema (https://www.nuscenes.org/nuscenes#data-format):
tokens are md5 hex digests of what the row is (so the same arguments give the same
tokens), quaternions ``(w, x, y, z)``, timestamps in microseconds. See
:mod:`dgfusion.data.synthetic` for the layout and the extra annotation fields.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

from dgfusion.conventions import CAMERA_NAMES
from dgfusion.data.nuscenes_splits import MINI_TRAIN, MINI_VAL, MINI_VERSION, TRAINVAL_VERSION, devkit_split
from dgfusion.data.synthetic import scene as sc
from dgfusion.data.synthetic import sensors as ss

LIDAR_TRANSLATION = (0.943, 0.0, 1.84)
LIDAR_YAW = -np.pi / 2
# channel: (translation in the ego frame, yaw [deg], focal length, cx, cy) for 1600x900 images.
CAMERA_RIGS: dict[str, tuple[tuple[float, float, float], float, float, float, float]] = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4, 816.3, 491.5),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.8, 807.9, 495.3),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.6, 826.6, 479.8),
    "CAM_BACK": ((0.03, 0.0, 1.57), 180.0, 809.2, 829.2, 481.8),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.7, 817.8, 451.9),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 1259.5, 807.3, 501.2),
}
CAMERA_TIME_OFFSETS_US = {
    "CAM_FRONT": 0, "CAM_FRONT_RIGHT": 8_000, "CAM_BACK_RIGHT": 16_000,
    "CAM_BACK": 24_000, "CAM_BACK_LEFT": -16_000, "CAM_FRONT_LEFT": -8_000,
}
CATEGORIES = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
    "vehicle.truck",
)
ATTRIBUTES = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)
VISIBILITY_LEVELS = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
    "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)
BASE_TIMESTAMP_US = 1_600_000_000_000_000


def scene_names(n: int) -> tuple[str, list[str], dict]:
    """Version, scene names (train scenes first) and split record for ``n`` scenes.

    Up to 10 scenes: ``v1.0-mini`` with the official mini names (val: 0 scenes
    for n = 1, 1 for 2-5, 2 for 6-10). More: ``v1.0-trainval``, 15% val.
    """
    if n <= 10:
        n_val = 0 if n == 1 else (1 if n <= 5 else 2)
        train, val = MINI_TRAIN[: n - n_val], MINI_VAL[:n_val]
        version = MINI_VERSION
    else:
        from nuscenes.utils import splits as nus_splits

        n_val = max(1, int(round(0.15 * n)))
        if n - n_val > len(nus_splits.train) or n_val > len(nus_splits.val):
            raise ValueError(f"scenes: at most {len(nus_splits.train) + len(nus_splits.val)} supported, got {n}")
        train, val = nus_splits.train[: n - n_val], nus_splits.val[:n_val]
        version = TRAINVAL_VERSION
    record = {"version": version, "train": list(train), "val": list(val),
              "train_split": devkit_split("train", version), "val_split": devkit_split("val", version)}
    return version, list(train) + list(val), record



def annotation_row(seed, index, key_index, j, sample_token, box, obj: sc.Objects, origin, heading,
                num_pts: int, visibility: str) -> dict:
    xy = origin + rot2(heading) @ box[:2]
    attribute = obj.attribute[j]
    return {
        "token": token_of(seed, "ann", index, key_index, j),
        "sample_token": sample_token,
        "instance_token": "",
        "visibility_token": visibility,
        "attribute_tokens": [token_of("attribute", attribute)] if attribute else [],
        "translation": [float(xy[0]), float(xy[1]), float(box[2])],
        "size": [float(box[4]), float(box[3]), float(box[5])],
        "rotation": yaw_quaternion(heading + box[6]),
        "prev": "", "next": "",
        "num_lidar_pts": num_pts,
        "num_radar_pts": 0,
        "dgfusion_hardness": obj.hardness[j],
        "dgfusion_hard_kind": obj.hard_kind[j],
    }



def static_tables(tables: dict) -> None:
    """Category, attribute, visibility and sensor tables (tokens derived from names)."""
    for i, name in enumerate(CATEGORIES):
        tables["category"].append({"token": token_of("category", name), "name": name,
                                   "description": f"nuScenes category {name}", "index": i + 1})
    for name in ATTRIBUTES:
        tables["attribute"].append({"token": token_of("attribute", name), "name": name,
                                    "description": f"nuScenes attribute {name}"})
    for token, level in VISIBILITY_LEVELS:
        tables["visibility"].append({"token": token, "level": level,
                                     "description": f"visibility of whole object is between {level[1:]} %"})
    for ch in ("LIDAR_TOP",) + CAMERA_NAMES:
        tables["sensor"].append({"token": token_of("sensor", ch), "channel": ch,
                                 "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})



def calibrations(tables: dict, seed: int, image_size: tuple[int, int], index: int) -> dict[str, str]:
    """One calibrated_sensor row per sensor and scene; returns channel -> token."""
    out = {}
    for ch in ("LIDAR_TOP",) + CAMERA_NAMES:
        token = token_of(seed, "calib", index, ch)
        if ch == "LIDAR_TOP":
            translation, rotation, intrinsic = list(LIDAR_TRANSLATION), yaw_quaternion(LIDAR_YAW), []
        else:
            cam = camera(ch, image_size)
            translation = list(CAMERA_RIGS[ch][0])
            rotation = [float(v) for v in Quaternion(matrix=cam.rotation).elements]
            intrinsic = cam.intrinsic.tolist()
        tables["calibrated_sensor"].append({"token": token, "sensor_token": token_of("sensor", ch),
                                            "translation": translation, "rotation": rotation,
                                            "camera_intrinsic": intrinsic})
        out[ch] = token
    return out



def camera(channel: str, size: tuple[int, int]) -> ss.Camera:
    """The ``channel`` camera for ``(H, W)`` images: nuScenes intrinsics scaled from 1600x900."""
    _, yaw_deg, f, cx, cy = CAMERA_RIGS[channel]
    h, w = size
    sx, sy = w / 1600.0, h / 900.0
    intrinsic = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
    yaw = np.deg2rad(yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return ss.Camera(intrinsic, np.stack([right, down, forward], axis=1), (h, w))



def sample_data_row(token, sample_token, calib_token, ts, key, filename, fmt, height, width) -> dict:
    return {"token": token, "sample_token": sample_token, "ego_pose_token": token,
            "calibrated_sensor_token": calib_token, "timestamp": int(ts), "fileformat": fmt,
            "is_key_frame": bool(key), "height": int(height), "width": int(width), "filename": filename,
            "prev": "", "next": ""}



def ego_pose_row(token: str, ts: int, origin: np.ndarray, heading: float, street_xy: np.ndarray) -> dict:
    xy = origin + rot2(heading) @ street_xy
    return {"token": token, "timestamp": int(ts), "rotation": yaw_quaternion(heading),
            "translation": [float(xy[0]), float(xy[1]), 0.0]}



def link(rows: list[dict]) -> None:
    """Fill ``prev`` / ``next`` of consecutive rows."""
    for a, b in zip(rows[:-1], rows[1:]):
        a["next"], b["prev"] = b["token"], a["token"]
    for r in rows:
        r.setdefault("prev", "")
        r.setdefault("next", "")



def write_map(path: Path, streets: list, size: float) -> None:
    """Semantic prior raster: 255 on road, parking and sidewalks of every street (0.1 m per pixel)."""
    import cv2

    n = int(np.ceil(size / 0.1))
    mask = np.zeros((n, n), np.uint8)
    for origin, heading, travel in streets:
        corners = np.array([[-100.0, -sc.BUILDING_Y], [travel + 100.0, -sc.BUILDING_Y],
                            [travel + 100.0, sc.BUILDING_Y], [-100.0, sc.BUILDING_Y]])
        xy = origin + corners @ rot2(heading).T
        px = np.stack([xy[:, 0] / 0.1, n - xy[:, 1] / 0.1], 1)
        cv2.fillPoly(mask, [np.round(px).astype(np.int32)], 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask).save(path, compress_level=1)



def token_of(*parts) -> str:
    """A 32-hex-digit token naming ``parts`` (deterministic)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()



def yaw_quaternion(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0))]



def rot2(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])
