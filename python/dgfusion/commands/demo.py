"""``dgfusion demo [--out DIR]``: the end-to-end demo, from data to a report (:mod:`dgfusion.tools.demo`)."""

from __future__ import annotations

import argparse
from dataclasses import replace

from dgfusion.commands.options import add_device, add_no_progress
from dgfusion.tools.demo import DemoSettings, run_demo


def configure_parser(parser: argparse.ArgumentParser) -> None:
    d, q = DemoSettings(), DemoSettings.quick()
    sizes = (("--steps", "training steps per model", "steps"), ("--scenes", "synthetic scenes", "scenes"),
             ("--samples-per-scene", "keyframes per scene", "samples_per_scene"))  # fmt: skip
    parser.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    for flag, text, name in sizes:  # None: the default of the run's size (full or --quick)
        parser.add_argument(flag, type=int, help=f"{text} (default {getattr(d, name)}, {getattr(q, name)} with --quick)")
    parser.add_argument("--time-budget", type=float, default=d.time_budget,
                        help=f"seconds for the whole demo; training stops early to fit (default {d.time_budget:.0f})")
    add_device(parser, default="cpu", help="device for training and inference (default cpu)")
    parser.add_argument("--quick", action="store_true", help="the smallest run through every stage (seconds, not minutes)")
    add_no_progress(parser, help="no progress bars (stage lines stay)")


def settings_from(args: argparse.Namespace) -> DemoSettings:
    """The run's settings: the full or ``--quick`` sizes, with the sizes given on the command line."""
    if not args.time_budget > 0:
        raise ValueError(f"demo: --time-budget must be > 0 seconds, got {args.time_budget}")
    base = DemoSettings.quick() if args.quick else DemoSettings(time_budget=args.time_budget)
    sizes = {k: getattr(args, k) for k in ("steps", "scenes", "samples_per_scene") if getattr(args, k) is not None}
    s = replace(base, **sizes, progress=not args.no_progress, device=args.device)
    if s.steps < 1 or s.scenes < 2 or s.samples_per_scene < 1:
        raise ValueError("demo: --steps and --samples-per-scene must be >= 1 and --scenes >= 2 (one is the val scene)")
    return s


def run(args: argparse.Namespace) -> int:
    run_demo(args.out, settings_from(args))
    return 0
