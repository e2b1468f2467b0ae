"""Model-level latency: DGFusion vs its BEVFusion baseline with the same encoders, in one run.

Goal: DGFusion's forward at most 1.10x the baseline's (the paper: 219.9 / 139.6 ms
= 1.58x, most of it in IFG). Both detectors come from one config (the baseline is
that config with ``dgfusion = None``) and run the same synthetic sample, in
alternation, in this process; see :mod:`dgfusion.tools.profile` for the method.

Three loads of the instance modules are measured, since untrained weights let
no proposal pass the paper's ``gamma = 0.7``:

- ``gamma 0.7``: the paper's threshold (with untrained weights: the empty-match path);
- ``gamma 0``, 5 proposals per task: 30 instances per modality, a trained model's
  load on a nuScenes-like frame;
- ``gamma 0``: every proposal becomes an instance (the upper bound of the work IFG,
  DIPM, PGIE and IGPE can get).

Run: ``python benchmarks/bench_model.py [--quick] [--config NAME] [--device cpu|cuda]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

GOAL_RATIO = 1.10
# Proposals per task of the middle load: 30 instances per modality, about what a trained
# head keeps above gamma 0.7 in a nuScenes frame (~30-40 annotated objects).
TYPICAL_PER_TASK = 5
PAPER_RATIO = 219.9 / 139.6


def main(argv: list[str] | None = None) -> list[dict]:
    """Prints the latency tables; returns one row per load."""
    args = _parser().parse_args(argv)
    from dgfusion.config import load_config
    from dgfusion.data.synthetic import make_dataset
    from dgfusion.engine.data import build_dataset
    from dgfusion.tools.profile import dgfusion_config, profile_pair, to_markdown

    if args.threads:
        torch.set_num_threads(args.threads)
    repeats, warmup = (3, 1) if args.quick else (args.repeats, args.warmup)
    rows = []
    with tempfile.TemporaryDirectory(prefix="dgfusion_bench_model_") as tmp:
        cfg = dgfusion_config(load_config(args.config))
        h, w = cfg.data.image_size
        root = Path(tmp) / "data"
        make_dataset(root, scenes=2, samples_per_scene=2, seed=0, image_size=(2 * h, 2 * w))
        dataset = build_dataset(cfg, root, None, split="val", training=False, work_dir=Path(tmp))
        per_task = cfg.dgfusion.proposals_per_task
        tasks = len(cfg.dgfusion.proposal_tasks)
        loads = [
            (f"gamma {cfg.dgfusion.gamma:g} (paper)", cfg.dgfusion.gamma, per_task),
            (f"gamma 0, {TYPICAL_PER_TASK * tasks} instances per modality", 0.0, TYPICAL_PER_TASK),
            (f"gamma 0, {per_task * tasks} instances per modality", 0.0, per_task),
        ]
        for load, gamma, k in loads:
            cfg.dgfusion.gamma, cfg.dgfusion.proposals_per_task = gamma, k
            torch.manual_seed(0)
            result = profile_pair(cfg, dataset, device=args.device, repeats=repeats, warmup=warmup, data_repeats=1)
            print(f"\n## {cfg.name}, {load}\n")
            print(to_markdown(result))
            models = result["models"]
            rows.append({
                "benchmark": f"model forward, {load}",
                "config": cfg.name,
                "device": result["device"],
                "baseline_ms": models["baseline"]["total_ms"],
                "dgfusion_ms": models["dgfusion"]["total_ms"],
                "ratio": result["ratio"],
                "cpu_ratio": result["cpu_ratio"],
                "encoder_ratio": result["encoder_ratio"],
                "goal": f"<= {GOAL_RATIO:.2f}x",
                "met": result["ratio"] <= GOAL_RATIO,
                "paper_ratio": PAPER_RATIO,
            })
    print("\n| load | baseline [ms] | DGFusion [ms] | DGFusion / baseline | (CPU time) | goal | paper | encoder check |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        mark = "met" if r["met"] else "NOT met"
        print(f"| {r['benchmark']} | {r['baseline_ms']:.1f} | {r['dgfusion_ms']:.1f} | {r['ratio']:.3f}x "
              f"| {r['cpu_ratio']:.3f}x | {r['goal']} ({mark}) | {r['paper_ratio']:.2f}x | {r['encoder_ratio']:.2f} |")
    print("\nencoder check: the encoders are identical in both models, so their time ratio should be ~1; "
          "far from 1, other jobs disturbed the run.")
    return rows


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 repeats after 1 warm-up")
    parser.add_argument("--config", default="dgfusion_small", help="DGFusion config (default: dgfusion_small)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    return parser


if __name__ == "__main__":
    main(sys.argv[1:])
