"""Synthetic nuScenes-format datasets with both kinds of hard instance.

``make_dataset(out_dir, scenes, samples_per_scene, seed)`` (CLI: ``dgfusion
make-dataset OUT --scenes N --samples-per-scene K --seed S``) writes a dataroot
that ``nuscenes.nuscenes.NuScenes(version, dataroot)`` loads and the devkit's
``DetectionEval`` evaluates, both unmodified:

- ``OUT/<version>/*.json``: all 13 devkit tables. ``<version>`` is ``v1.0-mini``
  for up to 10 scenes (official ``mini_train`` / ``mini_val`` scene names: 1 val
  scene for 2-5 scenes, 2 for 6-10, none for a single scene) and ``v1.0-trainval``
  beyond (official ``train`` / ``val`` names, 15% val), so the devkit's
  ``create_splits_scenes()`` finds them.
- ``OUT/splits.json``: ``{"version", "train": [scene names], "val": [...],
  "train_split", "val_split"}`` (the devkit split names, e.g. ``"mini_val"``) and
  ``"generator"`` (the arguments that made the set).
- ``OUT/samples/LIDAR_TOP/*.pcd.bin`` (keyframes, 2 Hz) and
  ``OUT/sweeps/LIDAR_TOP/*.pcd.bin`` (the 9 sweeps before each keyframe, so every
  keyframe, the first included, has 10 scans at 20 Hz): float32 ``(N, 5)`` x, y,
  z, intensity (0-255), ring (0 = lowest beam) in the LIDAR_TOP frame. Sweeps use
  ``sweep_azimuth_steps`` (a coarser azimuth resolution than keyframes, to stay fast).
- ``OUT/samples/CAM_*/*.jpg``: the six cameras at keyframes only, ``image_size``
  (H, W), nuScenes-like intrinsics (scaled from 1600x900) and extrinsics. Camera
  timestamps lag/lead the LiDAR keyframe by a few ms (``tables.CAMERA_TIME_OFFSETS_US``)
  and every sample_data has its own ego pose, as in nuScenes.
- ``OUT/maps/<token>.png``: one semantic-prior raster (road and sidewalks, 0.1 m
  per pixel, global frame) shared by all logs.

Frames: LIDAR_TOP sits 1.84 m above the ground, yawed -90 deg (its +x points to
the ego's right, as on the nuScenes car); ego poses are yaw-only with z = 0;
quaternions are ``(w, x, y, z)``; timestamps are microseconds.

Annotations (``sample_annotation``) cover objects within
:data:`ANNOTATION_RANGE` m of the ego at each keyframe, all 10 detection classes
with nuScenes category and attribute names. ``num_lidar_pts`` is the number of
keyframe points inside the box; ``num_radar_pts`` is 0 (no radar is simulated);
the visibility token bins the fraction of the object's pixels visible over the
six cameras (the nuScenes definition; z-buffer at :data:`VISIBILITY_SIZE` or the
image size if larger). Two extra fields, ignored by the devkit:

- ``dgfusion_hardness``: ``"easy"``, ``"lidar_hard"`` (sparse or missing in the
  LiDAR, clear in the images) or ``"camera_hard"`` (dense points, hard to see in
  the images); a property of the instance, the same on all its annotations.
- ``dgfusion_hard_kind``: ``"none"``; for lidar_hard ``"distant"`` (a vehicle
  36-46 m ahead/behind keeping the ego's speed), ``"small"`` (0.65-0.8 x the class
  size; pedestrians become ``human.pedestrian.child``) or ``"dark"`` (reflectivity
  0.003-0.01: few or no returns, normal appearance); for camera_hard ``"dim"``
  (12-25% contrast against the road colour) or ``"occluded"`` (a standing
  pedestrian or parked bicycle behind a foliage hedge: the cameras see leaves,
  85% of the LiDAR beams pass through its gaps).

Exactly ``round(fraction * objects_per_scene)`` objects per scene get each hard
label (a few may fail to find room and be dropped); the one-per-class objects
placed near the ego path are easy where the fractions allow, so hard instances
come mostly from the frequent classes. Instances with 0 points are kept (the
devkit's GT filter drops them at evaluation, as for real data). Natural
occlusion comes on top of the designed hardness: in a 10 x 10 set (seed 0,
defaults) about 30 annotations per keyframe, 19% of the easy ones within 40 m
have no points and 24% visibility level 1.
The same arguments give the same bytes.

The package: :mod:`~dgfusion.data.synthetic.scene` (street scenes: ego path, objects,
clutter), :mod:`~dgfusion.data.synthetic.sensors` (LiDAR and camera ray casting),
:mod:`~dgfusion.data.synthetic.tables` (the devkit table rows); this module writes a
dataset from them.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from dgfusion.conventions import CAMERA_NAMES
from dgfusion.data.nuscenes_splits import MINI_VERSION, SPLIT_FILE, TRAINVAL_VERSION
from dgfusion.data.synthetic import scene as sc
from dgfusion.data.synthetic import sensors as ss
from dgfusion.data.synthetic import tables as tb
from dgfusion.data.synthetic.tables import (
    BASE_TIMESTAMP_US,
    CAMERA_RIGS,
    CAMERA_TIME_OFFSETS_US,
    LIDAR_TRANSLATION,
    LIDAR_YAW,
    TABLES,
)

KEYFRAME_EVERY = 10  # LiDAR at 20 Hz, keyframes at 2 Hz
LIDAR_PERIOD_US = 50_000
ANNOTATION_RANGE = 60.0
VISIBILITY_SIZE = (180, 320)


@dataclass(frozen=True)
class SyntheticConfig:
    """Arguments of :func:`make_dataset` after validation."""

    scenes: int
    samples_per_scene: int
    seed: int
    image_size: tuple[int, int]
    objects_per_scene: int
    lidar_hard_fraction: float
    camera_hard_fraction: float
    azimuth_steps: int
    sweep_azimuth_steps: int


def make_dataset(
    out_dir: str | Path,
    scenes: int = 2,
    samples_per_scene: int = 3,
    seed: int = 0,
    image_size: tuple[int, int] = (96, 176),
    *,
    objects_per_scene: int = 32,
    lidar_hard_fraction: float = 0.2,
    camera_hard_fraction: float = 0.2,
    azimuth_steps: int = 1084,
    sweep_azimuth_steps: int = 361,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Write a synthetic nuScenes-format dataset to ``out_dir``; returns the dataroot.

    ``azimuth_steps`` per revolution for keyframes (HDL-32E at 20 Hz: ~1084),
    ``sweep_azimuth_steps`` for the non-key sweeps. See the module docstring for
    the layout and the extra annotation fields. Raises ``ValueError`` for
    non-positive counts, fractions outside [0, 1] or summing above 1, an
    unwritable ``out_dir`` or a non-empty one without ``overwrite``.
    """
    cfg = _validate(scenes, samples_per_scene, seed, image_size, objects_per_scene, lidar_hard_fraction,
                    camera_hard_fraction, azimuth_steps, sweep_azimuth_steps)
    root = _prepare(Path(out_dir), overwrite)
    version, names, splits = tb.scene_names(cfg.scenes)
    tables: dict[str, list[dict]] = {name: [] for name in TABLES}
    tb.static_tables(tables)
    duration = (cfg.samples_per_scene * KEYFRAME_EVERY - 1) * LIDAR_PERIOD_US * 1e-6
    map_size = sc.MAX_EGO_SPEED * duration + 2 * 100.0 + 40.0  # the longest street plus clutter and margin
    map_token = tb.token_of(cfg.seed, "map")
    streets = []
    scene_iter = range(cfg.scenes)
    if progress:
        from tqdm import tqdm

        scene_iter = tqdm(scene_iter, desc="scenes")
    for i in scene_iter:
        streets.append(_write_scene(root, tables, cfg, i, names[i], duration, map_size))
    tables["map"].append({
        "token": map_token, "log_tokens": [log["token"] for log in tables["log"]],
        "category": "semantic_prior", "filename": f"maps/{map_token}.png",
    })
    tb.write_map(root / "maps" / f"{map_token}.png", streets, map_size)
    table_dir = root / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows, indent=1))
    splits["generator"] = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.__dict__.items()}
    (root / SPLIT_FILE).write_text(json.dumps(splits, indent=1))
    return root


def _write_scene(root: Path, tables: dict, cfg: SyntheticConfig, index: int, name: str, duration: float,
                 map_size: float) -> tuple[np.ndarray, float, float]:
    """Generate one scene, write its sensor files and append its table rows.

    Returns the street's global placement ``(origin (2,), heading, ego travel)`` for the map.
    """
    seed = cfg.seed
    rng = np.random.default_rng([seed, index])
    scene = sc.generate_scene(rng, duration, cfg.objects_per_scene, cfg.lidar_hard_fraction, cfg.camera_hard_fraction)
    heading = float(rng.uniform(-np.pi, np.pi))
    travel = scene.ego_speed * duration
    centre = np.full(2, map_size / 2.0)
    origin = centre - tb.rot2(heading) @ np.array([travel / 2.0, 0.0])
    obj = scene.objects
    logfile = f"synth-{seed}-{index:04d}"
    log_token, scene_token = tb.token_of(seed, "log", index), tb.token_of(seed, "scene", index)
    tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": "synth",
                          "date_captured": "2026-01-01", "location": "synthetic-city"})
    calib = tb.calibrations(tables, cfg.seed, cfg.image_size, index)
    cameras = {ch: (tb.camera(ch, cfg.image_size), tb.camera(ch, VISIBILITY_SIZE)) for ch in CAMERA_NAMES}
    base_ts = BASE_TIMESTAMP_US + index * 100_000_000
    chains: dict[str, list[dict]] = {}
    sample_rows: list[dict] = []
    ann_by_object: dict[int, list[dict]] = {}
    for k in range(cfg.samples_per_scene * KEYFRAME_EVERY):
        t = k * LIDAR_PERIOD_US * 1e-6
        ts = base_ts + k * LIDAR_PERIOD_US
        key = k % KEYFRAME_EVERY == KEYFRAME_EVERY - 1
        key_index = k // KEYFRAME_EVERY
        sample_token = tb.token_of(seed, "sample", index, key_index)
        if key:
            sample_rows.append({"token": sample_token, "timestamp": ts, "scene_token": scene_token})
        ego_xy = scene.ego_xy(t)
        lidar_pose = np.array([ego_xy[0] + LIDAR_TRANSLATION[0], ego_xy[1] + LIDAR_TRANSLATION[1],
                               LIDAR_TRANSLATION[2], LIDAR_YAW])
        surfaces = ss.scene_surfaces(scene, t, lidar_pose)
        steps = cfg.azimuth_steps if key else cfg.sweep_azimuth_steps
        points = ss.lidar_scan(np.random.default_rng([seed, index, k, 0]), ss.LidarModel(), surfaces,
                               -LIDAR_TRANSLATION[2], lidar_pose, steps)
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
        _write_bytes(root / filename, points.tobytes())
        sd_token = tb.token_of(seed, "sd", index, "LIDAR_TOP", k)
        chains.setdefault("LIDAR_TOP", []).append(tb.sample_data_row(
            sd_token, sample_token, calib["LIDAR_TOP"], ts, key, filename, "pcd", 0, 0))
        tables["ego_pose"].append(tb.ego_pose_row(sd_token, ts, origin, heading, ego_xy))
        if not key:
            continue
        boxes = obj.boxes_at(t)
        in_range = np.linalg.norm(boxes[:, :2] - ego_xy, axis=1) < ANNOTATION_RANGE
        num_pts = ss.points_in_boxes(points, ss.to_frame(boxes, lidar_pose))
        projected = np.zeros(len(boxes), np.int64)
        visible = np.zeros(len(boxes), np.int64)
        for ch in CAMERA_NAMES:
            offset = CAMERA_TIME_OFFSETS_US[ch]
            rng_c = np.random.default_rng([seed, index, k, 1 + CAMERA_NAMES.index(ch)])
            image, proj, vis, cam_xy = _render_camera(scene, ch, *cameras[ch], t + offset * 1e-6, rng_c, len(boxes))
            projected += proj
            visible += vis
            cam_file = f"samples/{ch}/{logfile}__{ch}__{ts + offset}.jpg"
            _write_jpeg(root / cam_file, image)
            cam_sd = tb.token_of(seed, "sd", index, ch, k)
            chains.setdefault(ch, []).append(tb.sample_data_row(
                cam_sd, sample_token, calib[ch], ts + offset, True, cam_file, "jpg",
                cfg.image_size[0], cfg.image_size[1]))
            tables["ego_pose"].append(tb.ego_pose_row(cam_sd, ts + offset, origin, heading, cam_xy))
        level = visibility_level(projected, visible)
        for j in np.flatnonzero(in_range):
            ann_by_object.setdefault(int(j), []).append(tb.annotation_row(
                seed, index, key_index, int(j), sample_token, boxes[j], obj, origin, heading,
                int(num_pts[j]), str(int(level[j]))))
    tb.link(sample_rows)
    tables["sample"] += sample_rows
    for rows in chains.values():
        tb.link(rows)
        tables["sample_data"] += rows
    _append_instances(tables, seed, index, obj, ann_by_object)
    tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": len(sample_rows),
                            "first_sample_token": sample_rows[0]["token"],
                            "last_sample_token": sample_rows[-1]["token"], "name": name,
                            "description": f"synthetic street, seed {seed}, ego {scene.ego_speed:.1f} m/s"})
    return origin, heading, travel


def _render_camera(scene: sc.Scene, channel: str, camera: ss.Camera, vis_camera: ss.Camera, t: float,
                   rng: np.random.Generator, num_objects: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render ``channel`` at time ``t``: image, per-object projected and visible pixels, ego position.

    Visibility is counted on the image's own z-buffer when it is at least
    :data:`VISIBILITY_SIZE`, else on a box-only z-buffer at that size (buildings
    are left out: they stand behind every object).
    """
    ego_xy = scene.ego_xy(t)
    trans = CAMERA_RIGS[channel][0]
    pose = np.array([ego_xy[0] + trans[0], ego_xy[1] + trans[1], trans[2], 0.0])
    surf = ss.scene_surfaces(scene, t, pose)
    image, projected, visible = ss.render(camera, surf, -trans[2], pose, rng, num_objects)
    if camera.size[0] < vis_camera.size[0] or camera.size[1] < vis_camera.size[1]:
        occluders = _subset(surf, surf.pattern != 20)
        _, projected, visible = ss.render(vis_camera, occluders, -trans[2], pose, None, num_objects)
    return image, projected, visible, ego_xy


def visibility_level(projected: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """nuScenes visibility levels ``(N,)`` 1-4 from pixel counts over the six cameras.

    Level 1: 0-40% of the object's pixels visible, 2: 40-60%, 3: 60-80%, 4: 80-100%;
    an object no camera pixel meets is level 1.
    """
    fraction = np.where(projected > 0, visible / np.maximum(projected, 1), 0.0)
    return 1 + (fraction >= 0.4).astype(int) + (fraction >= 0.6) + (fraction >= 0.8)


def _append_instances(tables: dict, seed: int, index: int, obj: sc.Objects, ann_by_object: dict[int, list[dict]]) -> None:
    """Link each object's annotations and add them with their instance rows."""
    category_token = {row["name"]: row["token"] for row in tables["category"]}
    for j, anns in sorted(ann_by_object.items()):
        tb.link(anns)
        inst = tb.token_of(seed, "instance", index, j)
        for a in anns:
            a["instance_token"] = inst
        tables["sample_annotation"] += anns
        tables["instance"].append({"token": inst, "category_token": category_token[obj.category[j]],
                                   "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                   "last_annotation_token": anns[-1]["token"]})


def _subset(s: ss.Surfaces, mask: np.ndarray) -> ss.Surfaces:
    return ss.Surfaces(s.box[mask], s.reflectivity[mask], s.lidar_pass[mask], s.contrast[mask],
                       s.colour[mask], s.pattern[mask], s.object_index[mask])


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _write_jpeg(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, format="JPEG", quality=92)


def _validate(scenes, samples_per_scene, seed, image_size, objects_per_scene, lidar_hard_fraction,
              camera_hard_fraction, azimuth_steps, sweep_azimuth_steps) -> SyntheticConfig:
    for name, value in (("scenes", scenes), ("samples_per_scene", samples_per_scene),
                        ("objects_per_scene", objects_per_scene), ("azimuth_steps", azimuth_steps),
                        ("sweep_azimuth_steps", sweep_azimuth_steps)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    size = tuple(image_size) if isinstance(image_size, (tuple, list)) else ()
    if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 16 for v in size):
        raise ValueError(f"image_size must be (H, W) ints >= 16, got {image_size!r}")
    for name, value in (("lidar_hard_fraction", lidar_hard_fraction), ("camera_hard_fraction", camera_hard_fraction)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
            raise TypeError(f"{name} must be a number, got {type(value).__name__}")
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {value}")
    if lidar_hard_fraction + camera_hard_fraction > 1.0:
        raise ValueError("lidar_hard_fraction + camera_hard_fraction must not exceed 1, "
                         f"got {lidar_hard_fraction} + {camera_hard_fraction}")
    return SyntheticConfig(int(scenes), int(samples_per_scene), int(seed), (int(image_size[0]), int(image_size[1])),
                           int(objects_per_scene), float(lidar_hard_fraction), float(camera_hard_fraction),
                           int(azimuth_steps), int(sweep_azimuth_steps))


OUTPUTS = ("samples", "sweeps", "maps", SPLIT_FILE, MINI_VERSION, TRAINVAL_VERSION)


def _prepare(root: Path, overwrite: bool) -> Path:
    """Create ``root``; refuse a non-empty one unless ``overwrite`` (which removes only our outputs)."""
    if root.exists() and not root.is_dir():
        raise ValueError(f"out_dir {root} exists and is not a directory")
    if root.is_dir() and any(root.iterdir()):
        if not overwrite:
            raise ValueError(f"out_dir {root} is not empty; pass overwrite=True (--overwrite) to replace it")
        for name in OUTPUTS:
            p = root / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / ".dgfusion_write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"out_dir {root} is not writable: {exc}") from exc
    return root
