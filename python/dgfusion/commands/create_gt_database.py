"""``dgfusion create-gt-database``: the GT-sampling database of an info file's objects
(:func:`dgfusion.data.gt_sampling.create_gt_database`)."""

from __future__ import annotations

import argparse
import json

from dgfusion.commands.options import add_data_root, add_infos, add_no_progress
from dgfusion.data.gt_sampling import META_FILE, create_gt_database


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_data_root(parser)
    add_infos(parser)
    parser.add_argument("--split", default="train", help="split whose infos are read when --infos is absent (default: train)")
    parser.add_argument("--out", help="database folder (default: DATA_ROOT/dgfusion_gt_database_<split>)")
    parser.add_argument("--num-sweeps", type=int, default=10, help="sweeps per object cloud, keyframe included (default 10); "
                        "must equal the training config's data.num_sweeps")
    parser.add_argument("--close-radius", type=float, default=1.0, help="ego points removed as in training (default 1.0)")
    add_no_progress(parser)


def run(args: argparse.Namespace) -> int:
    path = create_gt_database(
        args.data_root, infos=args.infos, split=args.split, out=args.out, num_sweeps=args.num_sweeps,
        close_radius=args.close_radius, progress=not args.no_progress,
    )
    meta = json.loads((path / META_FILE).read_text())
    counts = ", ".join(f"{k} {v}" for k, v in meta["objects_per_class"].items() if v)
    print(f"wrote {meta['num_objects']} objects ({meta['num_points']} points) to {path}: {counts}")
    return 0
