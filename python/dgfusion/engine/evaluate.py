"""Evaluation: ``dgfusion evaluate CONFIG CHECKPOINT --data-root D [--eval-set mini_val]``.

Runs the checkpoint over the eval split, writes the nuScenes results JSON
(``results_nusc.json``, boxes in the global frame) and the devkit's metrics
(``metrics.json`` = the devkit summary plus the checkpoint and config; the devkit's own
``metrics_summary.json`` / ``metrics_details.json`` beside it), and prints mAP, NDS, the
TP errors and the per-class table. For DGFusion, ``metrics.json`` also holds
``instance_activity``: how often the EIP / C-HIP / L-HIP were non-empty over the eval
samples, their mean sizes, and how much PGIE and IGPE changed the maps (overall and near
the GT centres; :mod:`dgfusion.models.dgfusion.activity`).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from dgfusion.config.detector import DetectorConfig
from dgfusion.data.nuscenes_splits import devkit_split, find_version, split_names  # devkit_split: also importable from here
from dgfusion.models.dgfusion.activity import InstanceActivity, has_instance_modules
from dgfusion.structures import Detections, collate


def inference_amp_dtype(cfg) -> torch.dtype | None:
    """The autocast dtype of inference: the training one (``cfg.train.amp``), so that
    ``evaluate`` and ``predict`` give the same boxes on CUDA."""
    return getattr(torch, cfg.train.amp_dtype) if cfg.train.amp else None


def run_inference(
    model: nn.Module,
    dataset: Dataset,
    device: torch.device,
    *,
    batch_size: int = 1,
    workers: int = 0,
    amp_dtype: torch.dtype | None = None,
    progress: bool = True,
    activity=None,
) -> tuple[list[Detections], list[dict[str, Any]]]:
    """``model`` in eval mode over ``dataset`` in order; detections (on the CPU) and metas, one per sample.

    ``amp_dtype`` (float16 / bfloat16): autocast on CUDA; ignored on the CPU. ``activity``
    (an :class:`~dgfusion.models.dgfusion.activity.InstanceActivity`) adds up the
    model's ``last_matches`` and ``last_enhancement`` after each batch (DGFusion's
    ``measure_enhancement`` is on for the loop, then as it was).
    """
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers, collate_fn=collate)
    model.to(device).eval()
    detections: list[Detections] = []
    metas: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(dataset), desc="inference", dynamic_ncols=True, mininterval=1.0)
    use_amp = amp_dtype is not None and device.type == "cuda"
    autocast = torch.autocast(device_type="cuda", dtype=amp_dtype) if use_amp else contextlib.nullcontext()
    with torch.no_grad(), autocast, _measuring_enhancement(model, activity is not None):
        for batch in loader:
            out = model(batch.to(device, non_blocking=True))
            if not isinstance(out, list) or len(out) != batch.batch_size:
                raise TypeError(f"model returned {type(out).__name__} in eval mode; expected one Detections per sample")
            detections += [Detections(d.boxes.float().cpu(), d.scores.float().cpu(), d.labels.cpu()) for d in out]
            if activity is not None:
                activity.update(getattr(model, "last_matches", None))
                activity.update_enhancement(getattr(model, "last_enhancement", None))
            metas += batch.metas
            if bar is not None:
                bar.update(batch.batch_size)
    if bar is not None:
        bar.close()
    return detections, metas


@contextlib.contextmanager
def _measuring_enhancement(model: nn.Module, on: bool):
    """DGFusion's map-change measurement on for the block when ``on`` (a model without it: nothing)."""
    before = getattr(model, "measure_enhancement", None)
    if on and before is not None:
        model.measure_enhancement = True
    try:
        yield
    finally:
        if before is not None:
            model.measure_enhancement = before


def load_detector(cfg: DetectorConfig, checkpoint: str | Path) -> nn.Module:
    """The detector of ``cfg`` with the weights of ``checkpoint`` (checked against the model)."""
    from dgfusion.engine.checkpoint import load_model_weights
    from dgfusion.models import build_detector

    model = build_detector(cfg.model)
    load_model_weights(model, checkpoint, cfg.name)
    return model


def evaluate(
    cfg: DetectorConfig,
    checkpoint: str | Path,
    data_root: str | Path,
    *,
    infos: str | Path | Sequence[dict[str, Any]] | None = None,
    out_dir: str | Path | None = None,
    eval_set: str = "val",
    device: str | None = None,
    batch_size: int = 1,
    workers: int = 0,
    progress: bool = True,
    breakdown: bool = False,
) -> dict[str, Any]:
    """Evaluates ``checkpoint`` on ``eval_set``; returns the devkit summary (``mean_ap``, ``nd_score``, ...).

    ``breakdown``: also the hard-instance breakdown and recall
    (:func:`dgfusion.evaluation.breakdown.evaluate_breakdown`, ``breakdown.json`` / ``.md`` in ``out_dir``).

    The devkit evaluates exactly the samples of the infos (the whole split unless
    ``infos`` selects fewer). ``out_dir`` defaults to ``<checkpoint dir>/eval_<checkpoint name>``.
    """
    from dgfusion.checks import at_least
    from dgfusion.data.readers.nuscenes import open_nuscenes
    from dgfusion.engine.data import build_dataset
    from dgfusion.engine.distributed import resolve_device
    from dgfusion.evaluation.nuscenes import export_results, format_metrics, run_detection_eval, write_results

    at_least("--batch-size", batch_size, 1)
    at_least("--workers", workers, 0)
    dev = resolve_device(device)
    checkpoint = Path(checkpoint)
    out = Path(out_dir) if out_dir is not None else checkpoint.parent / f"eval_{checkpoint.stem}"
    model = load_detector(cfg, checkpoint)
    version = find_version(data_root)
    info_split, devkit_set = split_names(data_root, eval_set, version)
    dataset = build_dataset(cfg, data_root, infos, split=info_split, training=False, work_dir=out)
    activity = InstanceActivity() if has_instance_modules(model) else None
    detections, metas = run_inference(
        model, dataset, dev, batch_size=batch_size, workers=workers, progress=progress,
        amp_dtype=inference_amp_dtype(cfg), activity=activity,
    )
    results_path = write_results(export_results(detections, metas), out / "results_nusc.json")
    nusc = open_nuscenes(data_root, version)  # once, for the metric and the breakdown
    summary = run_detection_eval(nusc, results_path, devkit_set, out, sample_tokens=[m["token"] for m in metas])
    report = {"checkpoint": str(checkpoint), "config_name": cfg.name, "eval_set": eval_set, "num_samples": len(metas), **summary}
    if activity is not None:
        report["instance_activity"] = activity.summary()
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    print(format_metrics(summary))
    if activity is not None:
        print(activity.format())
    if breakdown:
        from dgfusion.evaluation.breakdown import evaluate_breakdown, to_markdown

        tokens = [m["token"] for m in metas]
        print(to_markdown(evaluate_breakdown(nusc, results_path, devkit_set, out, sample_tokens=tokens)))
    print(f"results: {results_path}\nmetrics: {out / 'metrics.json'}")
    return summary
