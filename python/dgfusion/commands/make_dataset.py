"""``dgfusion make-dataset OUT``: a synthetic nuScenes-format dataset (:func:`dgfusion.data.synthetic.make_dataset`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dgfusion.data.synthetic import make_dataset


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="output dataroot")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--samples-per-scene", type=int, default=3, help="keyframes per scene (2 Hz)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, nargs=2, default=(96, 176), metavar=("H", "W"))
    parser.add_argument("--objects-per-scene", type=int, default=32)
    parser.add_argument("--lidar-hard-fraction", type=float, default=0.2)
    parser.add_argument("--camera-hard-fraction", type=float, default=0.2)
    parser.add_argument("--azimuth-steps", type=int, default=1084, help="per revolution, keyframes")
    parser.add_argument("--sweep-azimuth-steps", type=int, default=361, help="per revolution, non-key sweeps")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in OUT")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    root = make_dataset(
        args.out, args.scenes, args.samples_per_scene, args.seed, tuple(args.image_size),
        objects_per_scene=args.objects_per_scene, lidar_hard_fraction=args.lidar_hard_fraction,
        camera_hard_fraction=args.camera_hard_fraction, azimuth_steps=args.azimuth_steps,
        sweep_azimuth_steps=args.sweep_azimuth_steps, overwrite=args.overwrite, progress=not args.quiet,
    )
    splits = json.loads((root / "splits.json").read_text())
    print(f"wrote {splits['version']} with {len(splits['train'])} train / {len(splits['val'])} val scenes to {root}")
    return 0
