"""``dgfusion compare RUN_A RUN_B``: two evaluation runs side by side (:mod:`dgfusion.evaluation.compare`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dgfusion.evaluation.compare import compare_runs, format_table, rows_to_json


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_a", metavar="RUN_A", help="metrics JSON or evaluation folder of the first run (the reference)")
    parser.add_argument("run_b", metavar="RUN_B", help="metrics JSON or evaluation folder of the second run")
    parser.add_argument("--names", nargs=2, metavar=("A", "B"), help="column names (default: the run paths)")
    parser.add_argument("--out", type=Path, help="also write the table as markdown to this file")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON to this file")


def run(args: argparse.Namespace) -> int:
    name_a, name_b = args.names or (Path(args.run_a).name, Path(args.run_b).name)
    rows = compare_runs(args.run_a, args.run_b)
    table = format_table(rows, name_a, name_b)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows_to_json(rows), indent=2))
    return 0
