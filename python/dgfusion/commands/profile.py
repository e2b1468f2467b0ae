"""``dgfusion profile CONFIG``: per-component latency of DGFusion and its baseline (:mod:`dgfusion.tools.profile`)."""

from __future__ import annotations

import argparse

from dgfusion.commands.options import add_device, add_infos
from dgfusion.tools.profile import run_profile, to_markdown, write_profile


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="named config or YAML (DGFusion: its baseline is profiled alongside; LiDAR-only: alone)")
    add_device(parser, default="cpu")
    parser.add_argument("--checkpoint", help="weights of DGFusion or of the baseline (shared weights go to both)")
    parser.add_argument("--repeats", type=int, default=10, help="timed forwards (median; default 10)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed forwards first (default 3)")
    parser.add_argument("--data-root", help="nuScenes-format data (default: a tiny synthetic dataset in a temp dir)")
    add_infos(parser)
    parser.add_argument("--split", default="val", help="split of the profiled sample (default: val)")
    parser.add_argument("--index", type=int, default=0, help="sample index (default: 0)")
    parser.add_argument("--gamma", type=float, help="override the proposal score threshold, in [0, 1] (0: full load when untrained)")
    parser.add_argument("--threads", type=int, help="CPU threads of torch and of the Rust kernels, >= 1 (default: their own)")
    parser.add_argument("--out", help="also write profile.json and profile.md into this folder")


def run(args: argparse.Namespace) -> int:
    result = run_profile(
        args.config, device=args.device, checkpoint=args.checkpoint, repeats=args.repeats, warmup=args.warmup,
        data_root=args.data_root, infos=args.infos, split=args.split, index=args.index, gamma=args.gamma,
        threads=args.threads,
    )
    print(to_markdown(result))
    if args.out:
        write_profile(result, args.out)
    return 0
