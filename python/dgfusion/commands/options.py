"""Options that several commands share, each defined once."""

from __future__ import annotations

import argparse

DEVICES = ("cpu", "cuda")


def add_checkpoint_inputs(parser: argparse.ArgumentParser, *, checkpoint_help: str, infos_help: str) -> None:
    """``CONFIG CHECKPOINT --data-root D [--infos F]``: a trained model and the data it runs on."""
    parser.add_argument("config", help="a named config or a YAML file (the one the checkpoint was trained with)")
    parser.add_argument("checkpoint", help=checkpoint_help)
    add_data_root(parser)
    add_infos(parser, infos_help)


def add_data_root(parser: argparse.ArgumentParser) -> None:
    """``--data-root``, required."""
    parser.add_argument("--data-root", required=True, help="nuScenes-format data root")


def add_infos(parser: argparse.ArgumentParser, what: str = "info file") -> None:
    """``--infos``; without it the command finds or creates the info file (:func:`dgfusion.engine.data.resolve_infos`)."""
    parser.add_argument("--infos", help=f"{what} (default: found in or created from the data root)")


def add_device(parser: argparse.ArgumentParser, default: str | None = None, help: str | None = None) -> None:
    """``--device cpu|cuda``; without a default, CUDA when available (:func:`dgfusion.engine.distributed.resolve_device`)."""
    if default is None and help is None:
        help = "default: cuda when available"
    parser.add_argument("--device", choices=DEVICES, default=default, help=help)


def add_no_progress(parser: argparse.ArgumentParser, help: str = "no progress bar") -> None:
    """``--no-progress``: the command's progress bars stay off."""
    parser.add_argument("--no-progress", action="store_true", help=help)
