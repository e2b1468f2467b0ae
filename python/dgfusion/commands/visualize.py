"""``dgfusion visualize``: PNG pictures of a sample, its detections and instance pairs, and training curves
(:mod:`dgfusion.tools.visualize`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dgfusion.commands.options import add_device, add_infos
from dgfusion.tools.visualize import draw_curves, visualize_sample


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", help="named config or YAML (needed for the sample pictures)")
    parser.add_argument("checkpoint", nargs="?", help="checkpoint of that config (default: random weights)")
    parser.add_argument("--data-root", help="nuScenes-format data root of the sample")
    add_infos(parser)
    parser.add_argument("--split", default="val", help="split to take the sample from (default: val)")
    parser.add_argument("--index", type=int, default=0, help="sample index in the split (default: 0)")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="hide predictions below this score, in [0, 1]")
    parser.add_argument("--work-dir", action="append", default=[], help="draw the training curves of this work dir (repeatable)")
    parser.add_argument("--gamma", type=float, help="DGFusion: override the proposal score threshold (in [0, 1]) for the pictures")
    parser.add_argument("--eta", type=float, help="DGFusion: override DIPM's stage-1 IoU threshold (in [0, 1]) for the pictures")
    add_device(parser, default="cpu")
    parser.add_argument("--out", default="visualize_out", help="folder for the PNGs (default: visualize_out)")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    written: list[Path] = []
    if args.work_dir:
        written.append(draw_curves(out / "curves.png", {Path(w).name: w for w in args.work_dir}))
    if args.config:
        if not args.data_root:
            raise ValueError("visualize: --data-root is needed to draw a sample")
        written += visualize_sample(
            args.config, args.checkpoint, args.data_root, out, infos=args.infos, split=args.split,
            index=args.index, score_threshold=args.score_threshold, device=args.device, gamma=args.gamma, eta=args.eta,
        )
    if not written:
        raise ValueError("visualize: give CONFIG (and --data-root) for sample pictures, or --work-dir for curves")
    for path in written:
        print(path)
    return 0
