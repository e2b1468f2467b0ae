"""The ``dgfusion`` command line.

Each sub-command is a module of :mod:`dgfusion.commands`, which exposes
``configure_parser(parser)`` and ``run(args) -> int``; modules are imported only
when their command runs, so ``dgfusion --help`` stays fast.

A user error (a bad value, a malformed table or config, a missing, unreadable or
unwritable file, a non-finite loss) prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

# (command, module, one-line help)
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("make-dataset", "dgfusion.commands.make_dataset", "write a synthetic nuScenes-format dataset"),
    ("create-infos", "dgfusion.commands.create_infos", "read a nuScenes root once and write the info file"),
    ("create-gt-database", "dgfusion.commands.create_gt_database", "write the GT-sampling database of an info file's objects"),
    ("train", "dgfusion.commands.train", "train a detector from a named config or YAML file"),
    ("evaluate", "dgfusion.commands.evaluate", "evaluate a checkpoint with the nuScenes devkit"),
    ("predict", "dgfusion.commands.predict", "run a checkpoint on samples, boxes in the LiDAR frame"),
    ("convert-checkpoint", "dgfusion.commands.convert_checkpoint", "convert an OpenPCDet TransFusion-L / BEVFusion checkpoint to ours"),
    ("compare", "dgfusion.commands.compare", "print two evaluation runs side by side"),
    ("profile", "dgfusion.commands.profile", "per-component latency of DGFusion and its baseline"),
    ("visualize", "dgfusion.commands.visualize", "draw BEV, camera and instance-pair pictures"),
    ("demo", "dgfusion.commands.demo", "the end-to-end demo: data, training, evaluation, report"),
)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dgfusion", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"dgfusion {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = _command_in(argv)
    for name, module, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            p.set_defaults(_module=module)
            importlib.import_module(module).configure_parser(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return run_cleanly(args.command, lambda: int(importlib.import_module(args._module).run(args) or 0))


def run_cleanly(command: str, body: Callable[[], int]) -> int:
    """Runs a command body; a user error is one line on stderr and exit status 2."""
    import yaml

    try:
        return body()
    except (ValueError, OSError, FloatingPointError, yaml.YAMLError) as exc:
        message = " ".join(str(exc).split())  # one line, even for multi-line YAML errors
        print(f"dgfusion {command}: error: {message}", file=sys.stderr)
        return 2


def _command_in(argv: list[str] | None) -> str | None:
    names = {name for name, _, _ in COMMANDS}
    return next((a for a in (argv or []) if a in names), None)


def _version() -> str:
    from dgfusion import __version__

    return __version__
