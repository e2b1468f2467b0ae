"""``dgfusion evaluate CONFIG CHECKPOINT --data-root D [--eval-set mini_val]`` (:func:`dgfusion.engine.evaluate.evaluate`)."""

from __future__ import annotations

import argparse

from dgfusion.commands.options import add_checkpoint_inputs, add_device, add_no_progress
from dgfusion.config import load_config
from dgfusion.engine.evaluate import evaluate


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_checkpoint_inputs(parser, checkpoint_help="checkpoint file (e.g. WORK_DIR/latest.pth)", infos_help="info file of the eval split")
    parser.add_argument("--out", help="output folder (default: next to the checkpoint)")
    parser.add_argument("--eval-set", default="val", help="split to evaluate: val, mini_val, or a custom split name")
    add_device(parser)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--workers", type=int, default=0, help="data-loader workers")
    add_no_progress(parser)
    parser.add_argument("--breakdown", action="store_true", help="also mAP/NDS by distance, visibility, volume, hardness and recall")


def run(args: argparse.Namespace) -> int:
    evaluate(
        load_config(args.config), args.checkpoint, args.data_root, infos=args.infos, out_dir=args.out,
        eval_set=args.eval_set, device=args.device, batch_size=args.batch_size, workers=args.workers,
        progress=not args.no_progress, breakdown=args.breakdown,
    )
    return 0
