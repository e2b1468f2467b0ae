"""``dgfusion create-infos``: read a nuScenes root once and write the info file (:func:`dgfusion.data.infos.create_infos`)."""

from __future__ import annotations

import argparse

from dgfusion.data.infos import create_infos


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data-root", required=True, help="nuScenes root (holds VERSION/, samples/, sweeps/)")
    parser.add_argument("--version", required=True, help="table folder, e.g. v1.0-mini or v1.0-trainval")
    parser.add_argument("--split", default="train", help="train, val, test, mini_train, mini_val, all, or a split-file key")
    parser.add_argument("--out", required=True, help="output info file (.pkl)")
    parser.add_argument("--max-sweeps", type=int, default=10, help="earlier LiDAR frames stored per keyframe")
    parser.add_argument("--no-check-files", action="store_true", help="do not require the sensor files to exist")


def run(args: argparse.Namespace) -> int:
    infos = create_infos(
        args.data_root, args.version, args.split, args.out, max_sweeps=args.max_sweeps, check_files=not args.no_check_files
    )
    boxes = sum(len(r["gt_boxes"]) for r in infos)
    print(f"wrote {len(infos)} info records ({boxes} boxes) of {args.version}/{args.split} to {args.out}")
    return 0
