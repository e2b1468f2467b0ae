"""Does the detector really learn? Two CPU runs through the real engine and the devkit metric.

1. Overfit: ``bevfusion_small`` trained on ONE synthetic sample (augmentation off) for a
   few hundred steps, then evaluated on that sample alone (the devkit's ``DetectionEval``
   restricted with :func:`dgfusion.evaluation.nuscenes.restrict_to_samples`): mAP should
   approach 1.
2. Short run: ``bevfusion_small`` trained on a small synthetic dataset, evaluated on its
   val split: mAP clearly above 0 and a falling loss.

    python benchmarks/learn_check.py --out /tmp/learn_check [--overfit-steps 300] [--short-steps 400]

The devkit's mAP averages over all 10 classes, so a sample lacking a class cannot reach 1;
the table also gives mAP* over the classes present. Prints a table and writes ``learn_check.json`` (numbers and loss curves) to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import json
import time
from pathlib import Path

import numpy as np
import torch

from dgfusion.config import DetectorConfig, merge
from dgfusion.configs import get_config
from dgfusion.data.infos import create_infos
from dgfusion.data.synthetic import make_dataset
from dgfusion.engine.data import build_dataset
from dgfusion.engine.distributed import DistContext
from dgfusion.engine.evaluate import run_inference
from dgfusion.engine.train import fit
from dgfusion.evaluation.nuscenes import export_results, load_nusc, make_detection_eval, write_results
from dgfusion.models import build_detector

NO_AUGMENT = {
    "flip_x": False, "flip_y": False, "rotation_range": [0.0, 0.0], "translation_std": 0.0,
    "scale_range": [1.0, 1.0], "image_resize_range": [0.465, 0.465], "image_rotation_range": [0.0, 0.0],
    "image_flip": False,
}  # fmt: skip


def train_and_eval(
    cfg: DetectorConfig, data_root: Path, train_records: list, eval_records: list, eval_set: str, work: Path
) -> dict:
    """Fits ``cfg`` on ``train_records``, evaluates on ``eval_records``; returns losses, mAP, NDS, time."""
    ctx = DistContext(0, 1, 0, torch.device("cpu"))
    torch.manual_seed(cfg.train.seed)
    model = build_detector(cfg)
    dataset = build_dataset(cfg, data_root, train_records, split="train", training=True)
    tic = time.perf_counter()
    result = fit(model, dataset, cfg, work, overwrite=True, ctx=ctx, workers=cfg.data.num_workers, progress=True)
    train_s = time.perf_counter() - tic
    eval_ds = build_dataset(cfg, data_root, eval_records, split=eval_set, training=False)
    dets, metas = run_inference(model, eval_ds, ctx.device, progress=False)
    path = write_results(export_results(dets, metas), work / "results_nusc.json")
    evaluator = make_detection_eval(
        load_nusc(data_root), path, eval_set, work / "eval", sample_tokens=[m["token"] for m in metas]
    )
    summary = evaluator.evaluate()[0].serialize()
    # the devkit averages over all 10 classes; a class without GT in these samples scores AP 0
    present = sorted({b.detection_name for b in evaluator.gt_boxes.all})
    losses = result.losses
    k = max(1, len(losses) // 10)
    return {
        "steps": result.step,
        "train_s": train_s,
        "loss_first": float(np.mean(losses[:k])),
        "loss_last": float(np.mean(losses[-k:])),
        "loss_curve": [float(np.mean(losses[i : i + k])) for i in range(0, len(losses), k)],
        "mAP": summary["mean_ap"],
        "mAP_present": float(np.mean([summary["mean_dist_aps"][c] for c in present])),
        "classes_present": present,
        "NDS": summary["nd_score"],
        "class_AP": summary["mean_dist_aps"],
        "num_eval_samples": len(metas),
    }


def overfit(out: Path, steps: int) -> dict:
    root = make_dataset(out / "data_overfit", scenes=2, samples_per_scene=2, seed=1, overwrite=True)
    records = create_infos(root, "v1.0-mini", "train")
    def richness(r):  # most classes, then most boxes, among the evaluable (labelled, with points) GT
        valid = r["valid_flag"] & (r["gt_labels"] >= 0)
        return len(set(r["gt_labels"][valid].tolist())), int(valid.sum())

    sample = max(records, key=richness)
    repeat = 25  # one "epoch" = 25 steps on the same sample, so checkpoints stay few
    cfg = merge(
        get_config("bevfusion_small"),
        {
            "data": {"augment": NO_AUGMENT, "cbgs": False, "num_workers": 0},
            "train": {"epochs": -(-steps // repeat), "max_steps": steps, "batch_size": 1, "lr": 2e-3,
                      "warmup_steps": 20, "log_interval": 25},
        },
    )  # fmt: skip
    res = train_and_eval(cfg, root, [sample] * repeat, [sample], "mini_train", out / "work_overfit")
    res["num_gt"] = int(np.sum(sample["valid_flag"] & (sample["gt_labels"] >= 0)))
    return res


def short_run(out: Path, steps: int) -> dict:
    root = make_dataset(out / "data_short", scenes=4, samples_per_scene=4, seed=2, overwrite=True)
    train_records = create_infos(root, "v1.0-mini", "train")
    val_records = create_infos(root, "v1.0-mini", "val")
    cfg = merge(
        get_config("bevfusion_small"),
        {"data": {"num_workers": 0}, "train": {"epochs": 100, "max_steps": steps, "batch_size": 1, "lr": 1e-3,
                                                "warmup_steps": 30, "log_interval": 10}},
    )  # fmt: skip
    return train_and_eval(cfg, root, train_records, val_records, "mini_val", out / "work_short")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--overfit-steps", type=int, default=300)
    parser.add_argument("--short-steps", type=int, default=400)
    parser.add_argument("--skip", choices=("overfit", "short"), action="append", default=[])
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    args.out.mkdir(parents=True, exist_ok=True)
    report = {}
    if "overfit" not in args.skip:
        report["overfit"] = overfit(args.out, args.overfit_steps)
    if "short" not in args.skip:
        report["short"] = short_run(args.out, args.short_steps)
    (args.out / "learn_check.json").write_text(json.dumps(report, indent=2))
    print(f"\n{'run':<10}{'steps':>7}{'train s':>9}{'loss first':>12}{'loss last':>11}{'ratio':>7}{'mAP':>8}{'mAP*':>8}{'NDS':>8}{'eval n':>8}")
    for name, r in report.items():
        print(
            f"{name:<10}{r['steps']:>7}{r['train_s']:>9.0f}{r['loss_first']:>12.3f}{r['loss_last']:>11.3f}"
            f"{r['loss_last'] / r['loss_first']:>7.2f}{r['mAP']:>8.3f}{r['mAP_present']:>8.3f}{r['NDS']:>8.3f}{r['num_eval_samples']:>8}"
        )
        print("  loss curve: " + " ".join(f"{v:.2f}" for v in r["loss_curve"]))
        print("  class AP: " + ", ".join(f"{k} {v:.2f}" for k, v in r["class_AP"].items()))
    print("mAP* = mean AP over the classes that have ground truth in the evaluated samples")


if __name__ == "__main__":
    main()
