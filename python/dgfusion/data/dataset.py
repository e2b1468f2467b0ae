"""``NuScenesDataset``: info records -> :class:`dgfusion.structures.Sample`.

Per item (all in numpy, then torch):

1. Points: the keyframe scan plus up to ``num_sweeps - 1`` earlier sweeps (evaluation:
   the most recent ones; training: a random choice among the stored sweeps, as
   mmdetection3d), each with its ego points removed in its own sensor frame
   (``|x| < r and |y| < r``, ``r = DataConfig.close_radius``), moved into the keyframe
   LiDAR frame with ``sensor2lidar``; column 4 (ring) is replaced by the time lag in
   seconds (0 for the keyframe); intensity is kept. A missing, truncated or empty
   keyframe scan is an error naming the file; an empty *sweep* is skipped with a
   warning (the sample is still right, only sparser).
2. Boxes: labels -1 dropped; in training, with ``use_valid_flag``, boxes without
   LiDAR or radar points dropped (mmdetection3d / BEVFusion).
3. Training: GT-sampling when ``data.gt_sampling.enabled`` (:mod:`dgfusion.data.gt_sampling`;
   the pasted boxes are appended, with ``box_index`` -1 and neutral per-box metadata),
   then the LiDAR augmentation (:mod:`dgfusion.data.augment`) moves points and
   boxes. Then (training and evaluation) points outside the point cloud range, and
   boxes whose centre is outside its BEV extent (mmdetection3d's ``ObjectRangeFilter``),
   are dropped.
4. Images (unless ``load_images`` is False, for a LiDAR-only detector: then the camera
   tensors hold 0 cameras): the six cameras of :data:`~dgfusion.conventions.CAMERA_NAMES` (in that
   order) loaded with PIL as RGB, resized/cropped (and in training flipped/rotated)
   to ``image_size``, scaled to [0, 1] and normalised with the ImageNet mean/std.
5. Voxels: :func:`dgfusion.ops.voxelize` with ``max_voxels_train`` / ``_eval``.

``meta``: ``token``, ``scene_name``, ``timestamp``, ``lidar_path``, ``lidar2ego``,
``ego2global`` (4x4 float64), ``num_sweeps_used``, and per kept box (aligned with
``gt_boxes``): ``hardness``, ``visibility``, ``num_lidar_pts``, ``num_radar_pts``,
``instance_tokens``, ``ann_tokens``, ``attributes``, ``gt_names``, ``velocity_valid``,
``box_index`` (the box's index in the info record).

Randomness: item ``i`` of epoch ``e`` draws from ``numpy.random.default_rng([seed, e, i])``
(set the epoch with :meth:`NuScenesDataset.set_epoch`), so results do not depend on
the number of DataLoader workers. Evaluation is deterministic.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from dgfusion.conventions import CAMERA_NAMES, CLASS_NAMES
from dgfusion.data import augment
from dgfusion.data.config import DataConfig, VoxelConfig
from dgfusion.data.geometry import pad_intrinsics
from dgfusion.data.points import POINT_DIM, load_points, read_scan, remove_close  # noqa: F401 (re-exported)
from dgfusion.data.readers import load_infos
from dgfusion.data.sampling import cbgs_indices, subset_indices
from dgfusion.structures import Sample

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PER_BOX_META = ("hardness", "visibility", "num_lidar_pts", "num_radar_pts", "instance_tokens", "ann_tokens", "attributes",
                "gt_names", "velocity_valid")  # fmt: skip


def load_image(path: Path, where: str = "") -> Image.Image:
    """An RGB PIL image, fully decoded; ``FileNotFoundError`` / ``ValueError`` naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"image file {path} does not exist{where}")
    try:
        with Image.open(path) as img:
            img.load()
            return img.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"image file {path} could not be decoded: {exc}{where}") from None


def normalise_image(image: Image.Image) -> np.ndarray:
    """PIL RGB -> ``(3, H, W)`` float32, ImageNet-normalised."""
    arr = np.asarray(image, dtype=np.float32) / 255.0
    return ((arr - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)


def in_range_bev(xy: np.ndarray, point_cloud_range) -> np.ndarray:
    """``(N, >=2)`` -> bool, strictly inside the BEV extent of the range (mmdetection3d's ``in_range_bev``)."""
    x0, y0, _, x1, y1, _ = point_cloud_range
    return (xy[:, 0] > x0) & (xy[:, 1] > y0) & (xy[:, 0] < x1) & (xy[:, 1] < y1)


def in_range_3d(xyz: np.ndarray, point_cloud_range) -> np.ndarray:
    x0, y0, z0, x1, y1, z1 = point_cloud_range
    return (xyz[:, 0] > x0) & (xyz[:, 1] > y0) & (xyz[:, 2] > z0) & (xyz[:, 0] < x1) & (xyz[:, 1] < y1) & (xyz[:, 2] < z1)


class NuScenesDataset(torch.utils.data.Dataset):
    """Info records (or an info file path) -> :class:`Sample` (see the module docstring).

    Records are used as the readers return them, validated
    (:mod:`dgfusion.data.records`); records built by hand go through
    :func:`~dgfusion.data.records.validate_records` first.

    ``training``: augmentations, random sweep choice, ``data.subset`` and ``data.cbgs``
    (``self.indices`` is then the CBGS list into ``self.infos``); otherwise every record
    once, in order. GT-sampling (training only) runs in the epochs below
    ``gt_sampling_epochs`` (None: every epoch; the trainer sets it for the fade).
    """

    def __init__(
        self,
        infos: list[dict[str, Any]] | str | Path,
        data_root: str | Path,
        data: DataConfig,
        voxel: VoxelConfig,
        training: bool,
        seed: int = 0,
        load_images: bool = True,
    ) -> None:
        records = load_infos(infos) if isinstance(infos, (str, Path)) else list(infos)
        if not records:
            raise ValueError("infos: no records")
        if data.num_sweeps < 1:
            raise ValueError(f"data.num_sweeps: expected >= 1 (the keyframe counts), got {data.num_sweeps}")
        if training:
            records = [records[i] for i in subset_indices(records, data.subset)]
        self.infos = records
        self.indices = cbgs_indices(records, seed, data.use_valid_flag) if training and data.cbgs else np.arange(len(records))
        self.data_root = Path(data_root)
        self.data = data
        self.voxel = voxel
        self.training = training
        self.seed = seed
        self.epoch = 0
        self.load_images = load_images
        self.gt_sampler = _gt_sampler(data, self.data_root) if training and data.gt_sampling.enabled else None
        self.gt_sampling_epochs: int | None = None

    def __len__(self) -> int:
        return int(len(self.indices))

    def set_epoch(self, epoch: int) -> None:
        """Changes the augmentation draws (call before each epoch, in every process)."""
        self.epoch = int(epoch)

    def _gt_sampling_on(self, rng) -> bool:
        fading = self.gt_sampling_epochs is not None and self.epoch >= self.gt_sampling_epochs
        return self.gt_sampler is not None and rng is not None and not fading

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        info = self.infos[int(self.indices[index])]
        rng = np.random.default_rng([self.seed, self.epoch, index]) if self.training else None
        where = f" (sample {info['token']})"
        pcr = tuple(float(v) for v in self.voxel.point_cloud_range)

        points, used = load_points(info, self.data_root, self.data.num_sweeps, self.data.close_radius, rng)
        keep = np.asarray(info["gt_labels"]) >= 0
        if self.training and self.data.use_valid_flag:
            keep &= np.asarray(info["valid_flag"], dtype=bool)
        box_index = np.flatnonzero(keep)
        boxes = np.asarray(info["gt_boxes"], dtype=np.float32)[box_index]
        labels = np.asarray(info["gt_labels"], dtype=np.int64)[box_index]
        pasted = np.zeros(len(box_index), dtype=np.int64)  # database points of each box (0: not pasted)
        if self._gt_sampling_on(rng):
            paste = self.gt_sampler.paste(points, np.asarray(info["gt_boxes"]), np.asarray(info["gt_labels"]), rng)
            points, pasted = paste.points, np.concatenate((pasted, paste.num_points))
            boxes = np.concatenate((boxes, paste.boxes))
            labels = np.concatenate((labels, paste.labels))
            box_index = np.concatenate((box_index, np.full(len(paste.boxes), -1, dtype=np.int64)))

        lidar_aug = augment.sample_lidar_augmentation(rng, self.data.augment) if rng is not None else np.eye(4)
        points = augment.transform_points(points, lidar_aug)
        boxes = augment.transform_boxes(boxes, lidar_aug)
        points = points[in_range_3d(points, pcr)]
        inside = in_range_bev(boxes, pcr)
        boxes, box_index, labels, pasted = boxes[inside], box_index[inside], labels[inside], pasted[inside]

        images, intrinsics, cam2lidar, lidar2image, img_aug = [], [], [], [], []
        for name in CAMERA_NAMES if self.load_images else ():
            cam = info["cams"].get(name)
            if cam is None:
                raise ValueError(f"camera {name} missing from the info record{where}")
            image = load_image(self.data_root / cam["path"], where)
            params = augment.sample_image_augmentation(image.size, tuple(self.data.image_size), self.data.augment, rng)
            images.append(normalise_image(augment.apply_image_augmentation(image, params)))
            img_aug.append(augment.image_aug_matrix(params))
            intrinsics.append(pad_intrinsics(cam["intrinsics"]))
            cam2lidar.append(cam["camera2lidar"])
            lidar2image.append(cam["lidar2image"])

        from dgfusion.ops import voxelize  # the compiled core; dgfusion.data stays importable without it

        max_voxels = self.voxel.max_voxels_train if self.training else self.voxel.max_voxels_eval
        voxels, coords, num_points = voxelize(
            points, self.voxel.voxel_size, pcr, self.voxel.max_points_per_voxel, max_voxels
        )
        meta = {
            "token": info["token"],
            "scene_name": info["scene_name"],
            "timestamp": info["timestamp"],
            "lidar_path": info["lidar_path"],
            "lidar2ego": np.asarray(info["lidar2ego"], dtype=np.float64),
            "ego2global": np.asarray(info["ego2global"], dtype=np.float64),
            "num_sweeps_used": used,
            "box_index": box_index,
        }
        for key in PER_BOX_META:
            meta[key] = _per_box(info[key], box_index, key)
        if (box_index < 0).any():  # a pasted box's points are its database points
            meta["num_lidar_pts"] = np.where(box_index < 0, pasted, meta["num_lidar_pts"])
            meta["gt_names"] = [CLASS_NAMES[c] if i < 0 else n for c, i, n in zip(labels, box_index, meta["gt_names"])]
        h, w = self.data.image_size

        def f32(a):
            return torch.from_numpy(np.ascontiguousarray(np.asarray(a, dtype=np.float32)))

        return Sample(
            points=f32(points),
            voxels=torch.as_tensor(voxels, dtype=torch.float32),
            voxel_coords=torch.as_tensor(coords, dtype=torch.int32),
            voxel_num_points=torch.as_tensor(num_points, dtype=torch.int32),
            images=f32(np.stack(images) if images else np.zeros((0, 3, h, w))),
            camera_intrinsics=f32(_stack_matrices(intrinsics)),
            camera2lidar=f32(_stack_matrices(cam2lidar)),
            lidar2image=f32(_stack_matrices(lidar2image)),
            img_aug_matrix=f32(_stack_matrices(img_aug)),
            lidar_aug_matrix=f32(lidar_aug),
            gt_boxes=f32(boxes.reshape(-1, 9)),
            gt_labels=torch.as_tensor(labels),
            meta=meta,
        )


def _stack_matrices(matrices: list) -> np.ndarray:
    """``(C, 4, 4)`` of the cameras' matrices (``(0, 4, 4)`` without cameras)."""
    return np.stack(matrices) if matrices else np.zeros((0, 4, 4))


# Per-box metadata of a pasted object (it has no annotation record).
PASTED_META = {"hardness": "unknown", "visibility": 0, "num_lidar_pts": 0, "num_radar_pts": 0, "instance_tokens": "",
               "ann_tokens": "", "attributes": "", "gt_names": "", "velocity_valid": True}  # fmt: skip


def _per_box(values, box_index: np.ndarray, key: str):
    """``values`` of the record's boxes ``box_index``; -1 (a pasted box) gets :data:`PASTED_META`."""
    if isinstance(values, np.ndarray):
        with_filler = np.concatenate((values, np.asarray([PASTED_META[key]], dtype=values.dtype)))
        return with_filler[np.where(box_index < 0, len(values), box_index)]
    return [values[i] if i >= 0 else PASTED_META[key] for i in box_index]


def _gt_sampler(data: DataConfig, data_root: Path):
    """The GT-sampler of ``data.gt_sampling``; its database must have the training sweep count."""
    from dgfusion.data.gt_sampling import GTSampler, database_path, load_gt_database

    path = database_path(data_root, data.gt_sampling)
    db = load_gt_database(path)
    if db.num_sweeps != data.num_sweeps:
        raise ValueError(
            f"GT database {path} holds {db.num_sweeps}-sweep objects, data.num_sweeps is {data.num_sweeps}; "
            f"rebuild it with dgfusion create-gt-database --num-sweeps {data.num_sweeps}"
        )
    return GTSampler(db, data.gt_sampling)
