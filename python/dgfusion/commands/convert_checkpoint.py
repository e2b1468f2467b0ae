"""``dgfusion convert-checkpoint --from openpcdet IN OUT --config C`` (:func:`dgfusion.engine.convert.convert_checkpoint`)."""

from __future__ import annotations

import argparse

from dgfusion.engine.convert import convert_checkpoint


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--from", dest="source_format", required=True, choices=("openpcdet",), help="the source's layout")
    parser.add_argument("input", help="the source checkpoint (.pth)")
    parser.add_argument("output", help="our checkpoint to write")
    parser.add_argument("--config", required=True, help="named config or YAML of the target model (e.g. bevfusion_paper)")
    parser.add_argument("--allow-partial", action="store_true", help="convert what maps; list the rest instead of failing")


def run(args: argparse.Namespace) -> int:
    convert_checkpoint(args.input, args.output, args.config, allow_partial=args.allow_partial)
    return 0
