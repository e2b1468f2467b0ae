"""Prediction: ``dgfusion predict CONFIG CHECKPOINT --data-root D [--samples TOKEN ...] [--out F]``.

Boxes stay in each sample's LiDAR frame, ``(x, y, z, dx, dy, dz, yaw, vx, vy)``. ``--out``
writes ``{token: {"boxes": [[9 floats], ...], "scores": [...], "labels": [...],
"names": [...]}}`` as JSON; without it the boxes are printed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from dgfusion.config.detector import DetectorConfig
from dgfusion.conventions import CLASS_NAMES
from dgfusion.structures import Detections


def predict(
    cfg: DetectorConfig,
    checkpoint: str | Path,
    data_root: str | Path,
    *,
    samples: Sequence[str] | None = None,
    infos: str | Path | None = None,
    split: str | None = None,
    device: str | None = None,
    batch_size: int = 1,
    score_threshold: float = 0.0,
    progress: bool = False,
) -> list[Detections]:
    """Detections (LiDAR frame, on the CPU) for ``samples`` (tokens; default every sample of ``split``).

    Without ``infos``, tokens are looked up in the infos of ``split`` (default: every
    scene, ``"all"``, when ``samples`` are given, else ``"val"``).

    One :class:`Detections` per token, in the order of ``samples`` (of the infos when
    ``samples`` is None), keeping boxes with ``score >= score_threshold``.
    """
    return predict_with_tokens(
        cfg, checkpoint, data_root, samples=samples, infos=infos, split=split, device=device,
        batch_size=batch_size, score_threshold=score_threshold, progress=progress,
    )[1]


def predict_with_tokens(
    cfg: DetectorConfig,
    checkpoint: str | Path,
    data_root: str | Path,
    *,
    samples: Sequence[str] | None = None,
    infos: str | Path | None = None,
    split: str | None = None,
    device: str | None = None,
    batch_size: int = 1,
    score_threshold: float = 0.0,
    progress: bool = False,
) -> tuple[list[str], list[Detections]]:
    """:func:`predict`, also returning the sample tokens in order."""
    from dgfusion.checks import at_least, in_range
    from dgfusion.engine.data import build_dataset, resolve_infos, select_tokens
    from dgfusion.engine.distributed import resolve_device
    from dgfusion.engine.evaluate import inference_amp_dtype, load_detector, run_inference

    at_least("--batch-size", batch_size, 1)
    in_range("--score-threshold", score_threshold, 0.0, 1.0)
    dev = resolve_device(device)
    model = load_detector(cfg, checkpoint)
    split = split or ("all" if samples else "val")
    records = resolve_infos(data_root, infos, split, work_dir=None)
    if samples:
        records = select_tokens(records, list(samples))
    dataset = build_dataset(cfg, data_root, records, split=split, training=False)
    detections, metas = run_inference(
        model, dataset, dev, batch_size=batch_size, progress=progress, amp_dtype=inference_amp_dtype(cfg)
    )
    kept = [_above(d, score_threshold) for d in detections]
    return [m["token"] for m in metas], kept


def _above(det: Detections, threshold: float) -> Detections:
    keep = det.scores >= threshold
    return Detections(det.boxes[keep], det.scores[keep], det.labels[keep])


def detections_to_json(tokens: Sequence[str], detections: Sequence[Detections]) -> dict[str, Any]:
    """``{token: {"boxes", "scores", "labels", "names"}}`` (plain lists)."""
    return {
        t: {
            "boxes": d.boxes.tolist(),
            "scores": d.scores.tolist(),
            "labels": d.labels.tolist(),
            "names": [CLASS_NAMES[i] if 0 <= i < len(CLASS_NAMES) else "other" for i in d.labels.tolist()],
        }
        for t, d in zip(tokens, detections)
    }


def format_detections(token: str, det: Detections, limit: int = 20) -> str:
    """A table of a sample's highest-scoring boxes."""
    lines = [f"sample {token}: {len(det)} boxes (LiDAR frame)"]
    lines.append("  class                 score      x       y       z      dx     dy     dz    yaw     vx     vy")
    order = det.scores.argsort(descending=True)[:limit]
    for i in order.tolist():
        label = int(det.labels[i])
        name = CLASS_NAMES[label] if 0 <= label < len(CLASS_NAMES) else "other"
        values = " ".join(f"{v:6.2f}" for v in det.boxes[i].tolist())
        lines.append(f"  {name:<20s}  {float(det.scores[i]):.3f}  {values}")
    return "\n".join(lines)
