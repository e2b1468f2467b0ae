"""``dgfusion predict CONFIG CHECKPOINT --data-root D [--samples TOKEN ...] [--out F]``: boxes in each sample's
LiDAR frame, printed or written as JSON (:func:`dgfusion.engine.predict.predict_with_tokens`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dgfusion.commands.options import add_checkpoint_inputs, add_device
from dgfusion.config import load_config
from dgfusion.engine.predict import detections_to_json, format_detections, predict_with_tokens


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_checkpoint_inputs(parser, checkpoint_help="checkpoint file", infos_help="info file holding the samples")
    parser.add_argument("--split", help="split whose infos are searched when --infos is absent (default: all with --samples, else val)")
    parser.add_argument("--samples", nargs="+", metavar="TOKEN", help="sample tokens (default: the whole split)")
    parser.add_argument("--out", help="write the boxes as JSON here instead of printing them")
    parser.add_argument("--score-threshold", type=float, default=0.0, help="keep boxes scoring at least this, in [0, 1] (default 0)")
    add_device(parser)


def run(args: argparse.Namespace) -> int:
    tokens, dets = predict_with_tokens(
        load_config(args.config), args.checkpoint, args.data_root, samples=args.samples, infos=args.infos,
        split=args.split, device=args.device, score_threshold=args.score_threshold,
    )
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(detections_to_json(tokens, dets)))
        print(f"wrote boxes of {len(tokens)} samples to {out}")
    else:
        for token, det in zip(tokens, dets):
            print(format_detections(token, det))
    return 0
