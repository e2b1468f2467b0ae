"""``dgfusion visualize``: PNG pictures of a sample, its detections, its instance pairs, and training curves.

- ``bev.png``: the LiDAR points from above, GT boxes (dashed) and predictions
  (solid, with scores), coloured by class;
- ``cameras.png``: the six camera images with the same boxes projected through
  ``lidar2image`` and ``img_aug_matrix`` (the model's own projection);
- ``pairs.png`` (DGFusion): EIP, C-HIP and L-HIP from ``model.last_matches``,
  drawn as lines between the LiDAR and camera instance centres over the
  magnitude ``||F||_2`` (over channels) of the BEV maps entering the fuser;
- ``curves.png``: the losses and learning rate of a work dir's ``log.jsonl``.

The drawing functions take plain tensors so they can be used from scripts;
:func:`visualize_sample` (what the command runs) loads a config, a checkpoint and a
sample of a dataset. Matplotlib runs
with the Agg backend (no display needed).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dgfusion.conventions import CAMERA_NAMES, CLASS_NAMES, BevGrid

PAIR_COLOURS = {"eip": "tab:green", "c_hip": "tab:blue", "l_hip": "tab:red"}
PAIR_LABELS = {"eip": "EIP", "c_hip": "C-HIP", "l_hip": "L-HIP"}
# Edges of the 8 corners of :func:`box_corners_3d` (bottom face, top face, pillars).
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def class_colour(label: int):
    """A fixed colour per class label (matplotlib's tab10), grey for ``-1``."""
    import matplotlib

    return matplotlib.colormaps["tab10"](int(label) % 10) if label >= 0 else (0.5, 0.5, 0.5, 1.0)


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """``(N, >=7)`` boxes -> ``(N, 4, 2)`` BEV corners (front-left, rear-left, rear-right, front-right)."""
    boxes = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    signs = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    local = signs[None] * boxes[:, None, 3:5]  # (N, 4, 2) along (heading, left)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = boxes[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    y = boxes[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack((x, y), axis=-1)


def box_corners_3d(boxes: np.ndarray) -> np.ndarray:
    """``(N, >=7)`` boxes (z at the centre) -> ``(N, 8, 3)``: bottom face then top face."""
    boxes = np.asarray(boxes, dtype=np.float64)
    bev = box_corners_bev(boxes)
    bottom = boxes[:, None, 2] - boxes[:, None, 5] / 2
    top = boxes[:, None, 2] + boxes[:, None, 5] / 2
    low = np.concatenate((bev, np.repeat(bottom[..., None], 4, axis=1)), axis=-1)
    high = np.concatenate((bev, np.repeat(top[..., None], 4, axis=1)), axis=-1)
    return np.concatenate((low, high), axis=1)


def project_to_image(xyz: np.ndarray, lidar2image: np.ndarray, img_aug_matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR ``(P, 3)`` -> pixel ``(P, 2)`` ``(u, v)`` of the augmented image and depth ``(P,)`` [m].

    As the model's depth hints: ``lidar2image`` projects, then the perspective
    divide, then ``img_aug_matrix`` (resize/crop/flip/rotation of the image).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    l2i = np.asarray(lidar2image, dtype=np.float64)
    aug = np.asarray(img_aug_matrix, dtype=np.float64)
    cam = xyz @ l2i[:3, :3].T + l2i[:3, 3]
    depth = cam[:, 2]
    uv1 = np.concatenate((cam[:, :2] / np.maximum(depth, 1e-5)[:, None], np.ones((len(xyz), 1))), axis=1)
    uv = uv1 @ aug[:3, :3].T + aug[:3, 3]
    return uv[:, :2], depth


def draw_bev(
    path: str | Path,
    points: torch.Tensor | np.ndarray,
    gt_boxes=None,
    gt_labels=None,
    pred_boxes=None,
    pred_scores=None,
    pred_labels=None,
    *,
    extent: Sequence[float] = (-54.0, -54.0, 54.0, 54.0),
    score_threshold: float = 0.3,
    title: str = "",
) -> Path:
    """Top view of ``points (P, >=3)`` with GT (dashed) and predictions (solid, score) in ``extent``
    ``(x_min, y_min, x_max, y_max)`` [m]; predictions below ``score_threshold`` are left out."""
    plt = _plt()
    pts = _np(points)
    x_min, y_min, x_max, y_max = extent
    fig, ax = plt.subplots(figsize=(8, 8))
    inside = (pts[:, 0] >= x_min) & (pts[:, 0] < x_max) & (pts[:, 1] >= y_min) & (pts[:, 1] < y_max)
    pts = pts[inside]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.6, c=pts[:, 2], cmap="viridis", linewidths=0, alpha=0.8)
    present: set[int] = set()
    for boxes, labels in ((gt_boxes, gt_labels),):
        for corners, label in zip(box_corners_bev(_boxes(boxes)), _labels(labels, boxes)):
            ax.add_patch(plt.Polygon(corners, fill=False, ls="--", lw=1.2, ec=class_colour(label)))
            present.add(label)
    boxes, scores, labels = _kept(pred_boxes, pred_scores, pred_labels, score_threshold)
    for box, corners, score, label in zip(boxes, box_corners_bev(boxes), scores, labels):
        colour = class_colour(label)
        ax.add_patch(plt.Polygon(corners, fill=False, lw=1.5, ec=colour))
        front = corners[[0, 3]].mean(axis=0)
        ax.plot([box[0], front[0]], [box[1], front[1]], color=colour, lw=1.0)
        ax.text(corners[:, 0].max(), corners[:, 1].max(), f"{score:.2f}", color=colour, fontsize=6)
        present.add(label)
    ax.plot(0, 0, marker="^", color="black", ms=6)
    _class_legend(ax, present, plt)
    ax.set_xlim(x_min, x_max)
    ax.set_ylim(y_min, y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (LiDAR)")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "BEV: GT dashed, predictions solid (score)")
    return _save(fig, path, plt)


def draw_cameras(
    path: str | Path,
    images: torch.Tensor | np.ndarray,
    lidar2image,
    img_aug_matrix,
    gt_boxes=None,
    gt_labels=None,
    pred_boxes=None,
    pred_scores=None,
    pred_labels=None,
    *,
    score_threshold: float = 0.3,
    camera_names: Sequence[str] = CAMERA_NAMES,
) -> Path:
    """The ``(N, 3, H, W)`` images (contrast-stretched for display, whatever their
    normalisation) with GT (dashed) and predicted (solid) boxes projected."""
    plt = _plt()
    imgs = _np(images)
    l2i = _np(lidar2image)
    aug = _np(img_aug_matrix)
    n, _, h, w = imgs.shape
    cols = 3
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows * h / w + 0.5), squeeze=False)
    gt = (_boxes(gt_boxes), _labels(gt_labels, gt_boxes), "--")
    boxes, _, labels = _kept(pred_boxes, pred_scores, pred_labels, score_threshold)
    pred = (boxes, labels, "-")
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i >= n:
            continue
        ax.imshow(_display_image(imgs[i]))
        for boxes_i, labels_i, style in (gt, pred):
            _draw_projected(ax, boxes_i, labels_i, l2i[i], aug[i], (h, w), style)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(camera_names[i] if i < len(camera_names) else f"camera {i}", fontsize=9)
    fig.suptitle("cameras: GT dashed, predictions solid")
    return _save(fig, path, plt)


def draw_pairs(
    path: str | Path,
    matches,
    grid: BevGrid,
    lidar_bev: torch.Tensor | None = None,
    camera_bev: torch.Tensor | None = None,
) -> Path:
    """EIP / C-HIP / L-HIP of one sample between instance centres, over ``||F||_2`` of
    ``lidar_bev (C_L, H, W)`` and ``camera_bev (C_C, H, W)`` (one panel each).

    ``matches`` is one sample's entry of ``model.last_matches`` (``eip`` rows
    ``[lidar, camera]``, ``c_hip`` rows ``[camera, lidar]``, ``l_hip`` rows
    ``[lidar, camera]``, with ``lidar_centres`` / ``camera_centres`` ``(N, 2)``).
    """
    plt = _plt()
    maps = [(name, m) for name, m in (("LiDAR BEV F_L", lidar_bev), ("camera BEV F_C", camera_bev)) if m is not None]
    if not maps:
        maps = [("instance pairs", None)]
    fig, axes = plt.subplots(1, len(maps), figsize=(7 * len(maps), 7), squeeze=False)
    lidar_xy = _np(matches.lidar_centres).reshape(-1, 2)
    camera_xy = _np(matches.camera_centres).reshape(-1, 2)
    segments = pair_segments(matches)
    for ax, (name, bev) in zip(axes.flat, maps):
        if bev is not None:
            magnitude = torch.as_tensor(bev).detach().float().norm(dim=0).cpu().numpy()
            ax.imshow(magnitude, origin="lower", cmap="magma", extent=(grid.x_min, grid.x_max, grid.y_min, grid.y_max))
        ax.scatter(lidar_xy[:, 0], lidar_xy[:, 1], marker="o", s=18, facecolors="none", edgecolors="white", label="LiDAR instance")
        ax.scatter(camera_xy[:, 0], camera_xy[:, 1], marker="x", s=18, c="cyan", label="camera instance")
        for kind, segs in segments.items():
            for k, (a, b) in enumerate(segs):
                ax.plot([a[0], b[0]], [a[1], b[1]], color=PAIR_COLOURS[kind], lw=1.5,
                        label=f"{PAIR_LABELS[kind]} ({len(segs)})" if k == 0 else None)
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: EIP {len(segments['eip'])}, C-HIP {len(segments['c_hip'])}, L-HIP {len(segments['l_hip'])}")
        ax.legend(loc="upper right", fontsize=7)
    return _save(fig, path, plt)


def pair_segments(matches) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Line segments ``(lidar centre, camera centre)`` of each pair kind."""
    lidar_xy = _np(matches.lidar_centres).reshape(-1, 2)
    camera_xy = _np(matches.camera_centres).reshape(-1, 2)
    out = {}
    for kind in ("eip", "c_hip", "l_hip"):
        rows = _np(getattr(matches, kind)).astype(np.int64).reshape(-1, 2)
        if kind == "c_hip":  # rows [camera, lidar]
            out[kind] = [(lidar_xy[li], camera_xy[ci]) for ci, li in rows]
        else:  # rows [lidar, camera]
            out[kind] = [(lidar_xy[li], camera_xy[ci]) for li, ci in rows]
    return out


def read_log(log_path: str | Path) -> list[dict]:
    """The ``kind == "step"`` records of a ``log.jsonl`` (see :func:`dgfusion.engine.train.fit`)."""
    log_path = Path(log_path)
    if log_path.is_dir():
        log_path = log_path / "log.jsonl"
    if not log_path.is_file():
        raise FileNotFoundError(f"visualize: no training log at {log_path}")
    records = []
    for number, line in enumerate(log_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise ValueError(f"visualize: {log_path} line {number} is not JSON") from None
        if not isinstance(rec, dict):
            raise ValueError(f"visualize: {log_path} line {number} is not a JSON object (a log record)")
        if rec.get("kind", "step") == "step" and "step" in rec:
            if "loss" not in rec or not isinstance(rec.get("losses", {}), dict):
                raise ValueError(f"visualize: {log_path} line {number} is a step record without 'loss' or with bad 'losses'")
            records.append(rec)
    return records


def draw_curves(path: str | Path, logs: dict[str, str | Path] | str | Path, title: str = "training") -> Path:
    """Total loss (and each loss term) and the learning rate over steps, from one or
    several work dirs (``{"name": work_dir}``), one colour per run."""
    plt = _plt()
    if not isinstance(logs, dict):
        logs = {Path(logs).name: logs}
    fig, (ax_loss, ax_lr) = plt.subplots(1, 2, figsize=(12, 4.5))
    for i, (name, log) in enumerate(logs.items()):
        records = read_log(log)
        if not records:
            raise ValueError(f"visualize: {log} holds no step records")
        colour = f"C{i}"
        steps = [r["step"] for r in records]
        marker = "o" if len(steps) < 20 else None  # a line of one point would not show
        ax_loss.plot(steps, [r["loss"] for r in records], color=colour, lw=2, marker=marker, label=f"{name}: loss")
        terms = sorted({k for r in records for k in r.get("losses", {})})
        for j, term in enumerate(terms):
            values = [r.get("losses", {}).get(term, np.nan) for r in records]
            ax_loss.plot(steps, values, color=colour, lw=0.8, ls=(0, (1 + j % 4, 1)), alpha=0.7, label=f"{name}: {term}")
        ax_lr.plot(steps, [r.get("lr", np.nan) for r in records], color=colour, marker=marker, label=name)
    ax_loss.set_yscale("symlog", linthresh=1e-3)
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("loss (weighted)")
    ax_loss.legend(fontsize=6, ncol=2)
    ax_lr.set_xlabel("step")
    ax_lr.set_ylabel("learning rate")
    ax_lr.legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, path, plt)


def visualize_sample(
    config,
    checkpoint: str | Path | None,
    data_root: str | Path,
    out_dir: str | Path,
    *,
    infos: str | Path | None = None,
    split: str = "val",
    index: int = 0,
    score_threshold: float = 0.3,
    device: str = "cpu",
    prefix: str = "",
    kinds: Sequence[str] = ("bev", "cameras", "pairs"),
    gamma: float | None = None,
    eta: float | None = None,
) -> list[Path]:
    """Runs the detector of ``config`` on sample ``index`` of ``split`` and draws it.

    Writes those of ``{prefix}bev.png``, ``{prefix}cameras.png`` and (DGFusion)
    ``{prefix}pairs.png`` named in ``kinds`` into ``out_dir``; returns their paths.
    ``gamma`` and ``eta`` override DGFusion's proposal score threshold and DIPM's
    stage-1 IoU threshold (to see the matching of a model whose proposals are not
    yet confident or not yet well placed).
    """
    import copy
    import dataclasses

    from dgfusion.checks import in_range
    from dgfusion.config.detector import DetectorConfig
    from dgfusion.config.presets import load_config
    from dgfusion.engine.data import build_dataset, check_index
    from dgfusion.engine.distributed import resolve_device

    in_range("--score-threshold", score_threshold, 0.0, 1.0)
    dev = resolve_device(device)
    cfg = copy.deepcopy(config) if isinstance(config, DetectorConfig) else load_config(config)
    for name, value in (("gamma", gamma), ("eta", eta)):
        if value is None:
            continue
        if cfg.dgfusion is None:
            raise ValueError(f"visualize: {name} given but config {cfg.name!r} is not DGFusion")
        cfg.dgfusion = dataclasses.replace(cfg.dgfusion, **{name: float(value)})  # checked like the config
    dataset = build_dataset(cfg, data_root, infos, split=split, training=False)
    check_index(index, dataset, f"split {split!r}")
    sample = dataset[index]
    model = _load_model(cfg, checkpoint, dev)
    detections, bev_maps = run_with_bev_capture(model, sample, dev)
    out_dir = Path(out_dir)
    token = str(sample.meta.get("token", sample.meta.get("sample_token", index)))
    extent = tuple(cfg.voxel.point_cloud_range[i] for i in (0, 1, 3, 4))
    gt = (sample.gt_boxes, sample.gt_labels)
    pred = (detections.boxes, detections.scores, detections.labels)
    written = []
    if "bev" in kinds:
        written.append(draw_bev(out_dir / f"{prefix}bev.png", sample.points, *gt, *pred, extent=extent,
                                score_threshold=score_threshold, title=f"{cfg.name}, sample {token}"))
    if "cameras" in kinds and len(sample.images):  # a LiDAR-only detector's samples hold no cameras
        written.append(draw_cameras(out_dir / f"{prefix}cameras.png", sample.images, sample.lidar2image,
                                    sample.img_aug_matrix, *gt, *pred, score_threshold=score_threshold))
    matches = getattr(model, "last_matches", None)
    if matches and "pairs" in kinds:
        grid = _grid_of(cfg, bev_maps)
        written.append(draw_pairs(out_dir / f"{prefix}pairs.png", matches[0], grid, *bev_maps))
    return written


def run_with_bev_capture(model, sample, device: str | torch.device = "cpu"):
    """Eval forward of one sample; returns its ``Detections`` and the ``(F_L, F_C)``
    of sample 0 as they enter ``model.fuse`` (after DGFusion's enhancement); ``(None, None)``
    for a detector without a fuser (LiDAR-only)."""
    from dgfusion.structures import collate

    captured: dict[str, torch.Tensor] = {}
    if not callable(getattr(model, "fuse", None)):
        with torch.no_grad():
            detections = model(collate([sample]).to(device))[0]
        return type(detections)(detections.boxes.cpu(), detections.scores.cpu(), detections.labels.cpu()), (None, None)
    original = model.fuse

    def capture(lidar_bev, camera_bev, *rest, **kw):
        captured["lidar"], captured["camera"] = lidar_bev[0].detach().cpu(), camera_bev[0].detach().cpu()
        return original(lidar_bev, camera_bev, *rest, **kw)

    model.fuse = capture
    try:
        with torch.no_grad():
            detections = model(collate([sample]).to(device))[0]
    finally:
        del model.fuse  # back to the class method
    detections = type(detections)(detections.boxes.cpu(), detections.scores.cpu(), detections.labels.cpu())
    return detections, (captured.get("lidar"), captured.get("camera"))


def _load_model(cfg, checkpoint, device: torch.device):
    from dgfusion.models import build_detector

    model = build_detector(cfg.model)
    if checkpoint:
        from dgfusion.engine.checkpoint import load_model_weights

        load_model_weights(model, checkpoint, cfg.name)
    return model.to(device).eval()


def _grid_of(cfg, bev_maps) -> BevGrid:
    """The BEV grid of the maps entering the fuser (their size fixes the cell)."""
    x_min, y_min, _, x_max, y_max, _ = cfg.voxel.point_cloud_range
    ref = next(m for m in bev_maps if m is not None)
    return BevGrid(x_min, y_min, x_max, y_max, (x_max - x_min) / ref.shape[-1])


def _draw_projected(ax, boxes, labels, l2i, aug, size, style) -> None:
    h, w = size
    for corners, label in zip(box_corners_3d(boxes), labels):
        uv, depth = project_to_image(corners, l2i, aug)
        if (depth < 0.5).any():
            continue  # behind or at the camera: the box would wrap around
        if not ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)).any():
            continue
        for a, b in BOX_EDGES:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=class_colour(label), lw=1.0, ls=style)


def _display_image(chw: np.ndarray) -> np.ndarray:
    img = np.transpose(chw, (1, 2, 0)).astype(np.float64)
    lo, hi = np.percentile(img, 1), np.percentile(img, 99)
    return np.clip((img - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def _class_legend(ax, labels: set[int], plt) -> None:
    handles = [plt.Line2D([], [], color=class_colour(k), lw=2, label=CLASS_NAMES[k] if 0 <= k < len(CLASS_NAMES) else "other")
               for k in sorted(labels)]
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7)


def _kept(boxes, scores, labels, threshold: float):
    b = _boxes(boxes)
    if len(b) == 0:
        return b, np.zeros(0), np.zeros(0, dtype=np.int64)
    s = _np(scores).reshape(-1) if scores is not None else np.ones(len(b))
    keep = s >= threshold
    return b[keep], s[keep], _labels(labels, boxes)[keep]


def _boxes(boxes) -> np.ndarray:
    if boxes is None:
        return np.zeros((0, 9))
    arr = _np(boxes)
    return arr.reshape(-1, arr.shape[-1]) if arr.size else np.zeros((0, 9))


def _labels(labels, boxes) -> np.ndarray:
    n = len(_boxes(boxes))
    return _np(labels).astype(np.int64).reshape(-1) if labels is not None else np.zeros(n, dtype=np.int64)


def _np(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


def _save(fig, path: str | Path, plt) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
