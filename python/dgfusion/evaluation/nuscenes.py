"""The nuScenes evaluation edge: results export and the devkit's ``DetectionEval``.

Export (:func:`export_results`) turns per-sample :class:`~dgfusion.structures.Detections`
(9-dim boxes in the keyframe's LiDAR frame) into the nuScenes results dict:

- centre: LiDAR -> ego -> global with the sample's ``lidar2ego`` and ``ego2global``
  (4x4, from the sample meta);
- ``size`` = wlh = ``(dy, dx, dz)`` (nuScenes' length is along the heading, our ``dx``);
- ``rotation``: quaternion ``(w, x, y, z)`` of ``R_ego2global @ R_lidar2ego @ Rz(yaw)``;
- ``velocity``: ``(vx, vy, 0)`` rotated the same way, first two components;
- ``attribute_name``: the default rule of mmdetection3d / BEVFusion (:func:`default_attribute`).

Metrics (:func:`run_detection_eval`) construct the devkit's ``DetectionEval`` unmodified and
call its ``evaluate()``. :func:`make_detection_eval` returns the constructed evaluator
(optionally restricted to some samples with :func:`restrict_to_samples`) for callers that want
the raw per-class metric data (recall curves, breakdowns).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from dgfusion.conventions import CLASS_NAMES, DX, DY, DZ, VX, VY, YAW
from dgfusion.data.nuscenes_splits import find_version, split_sample_tokens
from dgfusion.data.readers.nuscenes import open_nuscenes
from dgfusion.structures import Detections

# The data stage opens the devkit and names versions and splits; ``load_nusc``,
# ``find_version`` and ``split_sample_tokens`` stay importable from here.
load_nusc = open_nuscenes

# mmdetection3d's NuScenesDataset.DefaultAttribute (BEVFusion uses the same table).
DEFAULT_ATTRIBUTES: dict[str, str] = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "construction_vehicle": "vehicle.parked",
    "bus": "vehicle.moving",
    "trailer": "vehicle.parked",
    "barrier": "",
    "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider",
    "pedestrian": "pedestrian.moving",
    "traffic_cone": "",
}
MOVING_SPEED = 0.2  # m/s; above it a vehicle is "moving" and a cycle "with_rider"
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")

# Printed names of the devkit's TP errors.
TP_ERROR_NAMES: dict[str, str] = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}


def default_attribute(name: str, speed: float) -> str:
    """The attribute mmdetection3d assigns to a detection of class ``name`` moving at ``speed`` m/s."""
    if name not in DEFAULT_ATTRIBUTES:
        raise ValueError(f"default_attribute: unknown class name {name!r}")
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
    else:
        if name == "pedestrian":
            return "pedestrian.standing"
        if name == "bus":
            return "vehicle.stopped"
    return DEFAULT_ATTRIBUTES[name]


def lidar_boxes_to_global(
    boxes: np.ndarray, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR-frame boxes ``(K, 9)`` -> global ``translation (K, 3)``, ``rotation (K, 4)`` wxyz, ``velocity (K, 2)``.

    ``lidar2ego`` and ``ego2global`` are 4x4 rigid transforms. Non-finite velocities
    (e.g. ground truth of a single-frame instance) become 0, as the results format
    has no "unknown" velocity.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f"lidar_boxes_to_global: boxes must be (K, 9), got {tuple(boxes.shape)}")
    l2g = _rigid(ego2global, "ego2global") @ _rigid(lidar2ego, "lidar2ego")
    rot = l2g[:3, :3]
    translation = boxes[:, :3] @ rot.T + l2g[:3, 3]
    yaw = boxes[:, YAW]
    rz = np.zeros((len(boxes), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    rz[:, 1, 0], rz[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    rz[:, 2, 2] = 1.0
    if len(boxes):
        xyzw = Rotation.from_matrix(rot[None] @ rz).as_quat()
        rotation = xyzw[:, [3, 0, 1, 2]]
    else:
        rotation = np.zeros((0, 4))
    vel = np.nan_to_num(boxes[:, [VX, VY]], nan=0.0, posinf=0.0, neginf=0.0)
    velocity = (np.concatenate((vel, np.zeros((len(boxes), 1))), axis=1) @ rot.T)[:, :2]
    return translation, rotation, velocity


def detections_to_nusc(
    detections: Detections,
    meta: Mapping[str, Any],
    class_names: Sequence[str] = CLASS_NAMES,
    max_boxes: int = 500,
) -> list[dict[str, Any]]:
    """One sample's detections as nuScenes result boxes (the highest ``max_boxes`` scores).

    ``meta`` needs ``token`` (the sample token), ``lidar2ego`` and ``ego2global`` (4x4).
    Labels outside ``0 .. len(class_names) - 1`` are dropped.
    """
    token = _meta_value(meta, "token")
    boxes = _numpy(detections.boxes).reshape(-1, 9)
    scores = _numpy(detections.scores).reshape(-1)
    labels = _numpy(detections.labels).reshape(-1).astype(np.int64)
    if not (len(boxes) == len(scores) == len(labels)):
        raise ValueError(
            f"detections_to_nusc: sample {token}: boxes {len(boxes)}, scores {len(scores)}, labels {len(labels)} differ"
        )
    keep = (labels >= 0) & (labels < len(class_names))
    boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
    order = np.argsort(-scores, kind="stable")[:max_boxes]
    boxes, scores, labels = boxes[order], scores[order], labels[order]
    translation, rotation, velocity = lidar_boxes_to_global(
        boxes, _meta_value(meta, "lidar2ego"), _meta_value(meta, "ego2global")
    )
    out = []
    for i in range(len(boxes)):
        name = class_names[int(labels[i])]
        out.append(
            {
                "sample_token": str(token),
                "translation": translation[i].tolist(),
                "size": [float(boxes[i, DY]), float(boxes[i, DX]), float(boxes[i, DZ])],
                "rotation": rotation[i].tolist(),
                "velocity": velocity[i].tolist(),
                "detection_name": name,
                "detection_score": float(scores[i]),
                "attribute_name": default_attribute(name, math.hypot(*velocity[i])),
            }
        )
    return out


def export_results(
    detections: Sequence[Detections],
    metas: Sequence[Mapping[str, Any]],
    class_names: Sequence[str] = CLASS_NAMES,
    *,
    use_lidar: bool = True,
    use_camera: bool = True,
    max_boxes: int = 500,
) -> dict[str, Any]:
    """The nuScenes results dict ``{"meta": ..., "results": {token: [box, ...]}}``.

    Every sample of ``metas`` appears in ``results``, with an empty list when it has no
    detection (the devkit requires all samples of the split).
    """
    if len(detections) != len(metas):
        raise ValueError(f"export_results: {len(detections)} detections but {len(metas)} metas")
    results: dict[str, list[dict[str, Any]]] = {}
    for det, meta in zip(detections, metas):
        results[str(_meta_value(meta, "token"))] = detections_to_nusc(det, meta, class_names, max_boxes)
    return {
        "meta": {
            "use_camera": use_camera,
            "use_lidar": use_lidar,
            "use_radar": False,
            "use_map": False,
            "use_external": False,
        },
        "results": results,
    }


def write_results(results: Mapping[str, Any], path: str | Path) -> Path:
    """Writes a results dict as JSON (atomically) and returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(results))
    os.replace(tmp, path)
    return path


def detection_config(name_or_path: str | Path = "detection_cvpr_2019"):
    """A devkit ``DetectionConfig``: a devkit preset name or a JSON file."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig

    path = Path(name_or_path)
    if path.suffix == ".json":
        if not path.is_file():
            raise FileNotFoundError(f"detection config {path} does not exist")
        return DetectionConfig.deserialize(json.loads(path.read_text()))
    return config_factory(str(name_or_path))


def make_detection_eval(
    nusc,
    results_path: str | Path,
    eval_set: str,
    output_dir: str | Path,
    *,
    config=None,
    sample_tokens: Iterable[str] | None = None,
    verbose: bool = False,
):
    """The devkit's ``DetectionEval``, constructed (boxes loaded and filtered), not yet run.

    With ``sample_tokens`` the results file may cover only those samples: a copy
    (``output_dir/results_padded.json``) holds exactly the split's samples, empty for
    those without results (``DetectionEval`` insists on the whole split), and the
    evaluator is then restricted to ``sample_tokens``.
    """
    from nuscenes.eval.detection.evaluate import DetectionEval

    results_path = Path(results_path)
    if not results_path.is_file():
        raise FileNotFoundError(f"results file {results_path} does not exist")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    config = detection_config() if config is None else config
    if sample_tokens is not None:
        sample_tokens = list(sample_tokens)
        split = split_sample_tokens(nusc, eval_set)
        missing = sorted(set(sample_tokens) - set(split))
        if missing:
            raise ValueError(f"sample tokens not in split {eval_set!r}: {missing[:5]}")
        data = json.loads(results_path.read_text())
        data["results"] = {t: data["results"].get(t, []) for t in split}
        results_path = write_results(data, output_dir / "results_padded.json")
    with contextlib.ExitStack() as quiet:
        if not verbose:  # the devkit prints and draws progress bars while loading
            quiet.enter_context(contextlib.redirect_stdout(io.StringIO()))
            quiet.enter_context(contextlib.redirect_stderr(io.StringIO()))
        evaluator = DetectionEval(
            nusc, config=config, result_path=str(results_path), eval_set=eval_set, output_dir=str(output_dir), verbose=verbose
        )
    if sample_tokens is not None:
        restrict_to_samples(evaluator, sample_tokens)
    return evaluator


def restrict_to_samples(evaluator, sample_tokens: Iterable[str]):
    """Keeps only ``sample_tokens`` in a constructed ``DetectionEval`` (GT and predictions); returns it."""
    from nuscenes.eval.common.data_classes import EvalBoxes

    keep = list(dict.fromkeys(sample_tokens))
    for attr in ("gt_boxes", "pred_boxes"):
        boxes = getattr(evaluator, attr)
        filtered = EvalBoxes()
        for token in keep:
            filtered.add_boxes(token, list(boxes[token]) if token in boxes.boxes else [])
        setattr(evaluator, attr, filtered)
    evaluator.sample_tokens = keep
    return evaluator


def run_detection_eval(
    nusc,
    results_path: str | Path,
    eval_set: str,
    output_dir: str | Path,
    *,
    config=None,
    sample_tokens: Iterable[str] | None = None,
    verbose: bool = False,
) -> dict[str, Any]:
    """Runs the devkit's detection metric; returns (and writes to ``output_dir``) its summary.

    ``nusc`` is a ``NuScenes`` object or a data root (its version is found there). The
    returned dict is the devkit's ``DetectionMetrics.serialize()`` (``mean_ap``,
    ``nd_score``, ``tp_errors``, ``mean_dist_aps``, ``label_aps``, ``label_tp_errors``,
    ...) plus ``meta``; it is saved as ``metrics_summary.json`` with the per-class
    curves in ``metrics_details.json``.
    """
    if isinstance(nusc, (str, Path)):
        nusc = open_nuscenes(nusc)
    evaluator = make_detection_eval(
        nusc, results_path, eval_set, output_dir, config=config, sample_tokens=sample_tokens, verbose=verbose
    )
    metrics, metric_data = evaluator.evaluate()
    summary = metrics.serialize()
    summary["meta"] = dict(evaluator.meta)
    output_dir = Path(output_dir)
    (output_dir / "metrics_summary.json").write_text(json.dumps(summary, indent=2))
    (output_dir / "metrics_details.json").write_text(json.dumps(metric_data.serialize()))
    return summary


def format_metrics(summary: Mapping[str, Any]) -> str:
    """mAP, the TP errors, NDS and the per-class table, as the devkit prints them."""
    lines = [f"mAP: {summary['mean_ap']:.4f}"]
    lines += [f"{TP_ERROR_NAMES[k]}: {v:.4f}" for k, v in summary["tp_errors"].items()]
    lines.append(f"NDS: {summary['nd_score']:.4f}")
    lines += ["", "Per-class results:", "Object Class\tAP\tATE\tASE\tAOE\tAVE\tAAE"]
    tps = summary["label_tp_errors"]
    for name, ap in summary["mean_dist_aps"].items():
        errs = "\t".join(f"{tps[name][k]:.3f}" for k in TP_ERROR_NAMES)
        lines.append(f"{name:<20s}\t{ap:.3f}\t{errs}")
    return "\n".join(lines)


def _rigid(matrix: Any, name: str) -> np.ndarray:
    m = _numpy(matrix).astype(np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {m.shape}")
    return m


def _meta_value(meta: Mapping[str, Any], key: str) -> Any:
    if key not in meta:
        raise ValueError(f"sample meta has no {key!r} (keys: {', '.join(sorted(meta))})")
    return meta[key]


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().double().numpy()
    return np.asarray(value)
