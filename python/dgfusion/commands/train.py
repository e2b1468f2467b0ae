"""``dgfusion train CONFIG --data-root D --work-dir W [--resume | --init-from CKPT]`` (:func:`dgfusion.engine.train.train`)."""

from __future__ import annotations

import argparse
import os

from dgfusion.commands.options import add_data_root, add_device, add_infos, add_no_progress
from dgfusion.config import load_config
from dgfusion.engine.train import train


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="a named config (bevfusion_small, ...) or a YAML file")
    add_data_root(parser)
    add_infos(parser, "info file of the training split")
    parser.add_argument("--split", default="train", help="training split when --infos is absent (train, mini_train, all, ...)")
    parser.add_argument("--work-dir", required=True, help="folder for checkpoints, logs and TensorBoard events")
    parser.add_argument(
        "--resume", nargs="?", const=True, default=False, metavar="CHECKPOINT",
        help="continue from WORK_DIR/latest.pth (or the given checkpoint)",
    )
    parser.add_argument(
        "--overwrite", action="store_true",
        help="replace a run already in WORK_DIR: delete its checkpoints, log.jsonl, tensorboard/ and config.yaml "
        "first (without it, or --resume, such a work dir is an error)",
    )
    parser.add_argument(
        "--init-from", metavar="CHECKPOINT",
        help="start a new run from this checkpoint's weights, matched by name and shape (fresh optimiser and schedule)",
    )
    parser.add_argument("--allow-partial", action="store_true", help="with --init-from: tensors of another shape stay freshly initialised")
    parser.add_argument("--init-format", default="dgfusion", help="with --init-from: the checkpoint's format, dgfusion (default) or openpcdet (a TransFusion-L / BEVFusion file of OpenPCDet)")
    parser.add_argument("--epochs", type=int, help="override train.epochs")
    parser.add_argument("--max-steps", type=int, help="override train.max_steps (shortens the run and its schedule)")
    parser.add_argument("--stop-at-step", type=int, help="stop with a checkpoint after this step, schedule unchanged")
    parser.add_argument("--batch-size", type=int, help="override train.batch_size (per process)")
    add_device(parser)
    parser.add_argument("--workers", type=int, help="data-loader workers (override data.num_workers)")
    add_no_progress(parser)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    result = train(
        cfg, args.data_root, args.work_dir, infos=args.infos, resume=args.resume, overwrite=args.overwrite,
        epochs=args.epochs, max_steps=args.max_steps, batch_size=args.batch_size, device=args.device,
        workers=args.workers, stop_at_step=args.stop_at_step, progress=not args.no_progress, split=args.split,
        init_from=args.init_from, allow_partial=args.allow_partial, init_format=args.init_format,
    )
    if int(os.environ.get("RANK", "0")) == 0:  # one line under torchrun, not one per process
        print(f"trained {result.step} steps; checkpoint: {result.checkpoint}")
    return 0
