"""Markdown reports: metric tables of several runs, side-by-side breakdowns, pictures.

Used by ``dgfusion demo`` to write ``report.md``; the pieces are plain functions
so a user can assemble a report of their own runs.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping, Sequence

from dgfusion.evaluation.compare import compare_metrics, flatten_metrics, format_table

TP_COLUMNS = (("trans_err", "mATE"), ("scale_err", "mASE"), ("orient_err", "mAOE"), ("vel_err", "mAVE"), ("attr_err", "mAAE"))


def metrics_table(summaries: Mapping[str, Mapping]) -> str:
    """One row per run: mAP, NDS (in %) and the five TP errors of a devkit metrics summary."""
    head = ["Model", "mAP", "NDS"] + [name for _, name in TP_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in summaries.items():
        tp = s.get("tp_errors", {})
        cells = [name, _pct(s["mean_ap"]), _pct(s["nd_score"])] + [_num(tp.get(key)) for key, _ in TP_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_class_table(summaries: Mapping[str, Mapping]) -> str:
    """AP per class (in %), one column per run."""
    names = list(summaries)
    classes = list(next(iter(summaries.values())).get("mean_dist_aps", {}))
    lines = ["| Class | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for cls in classes:
        lines.append(f"| {cls} | " + " | ".join(_pct(summaries[n]["mean_dist_aps"].get(cls)) for n in names) + " |")
    return "\n".join(lines)


def comparison_table(run_a: Mapping, run_b: Mapping, name_a: str, name_b: str) -> str:
    """``B - A`` of two metric JSONs (devkit summaries or breakdowns), as ``dgfusion compare`` prints it."""
    rows = compare_metrics(flatten_metrics(dict(run_a)), flatten_metrics(dict(run_b)))
    return format_table(rows, name_a, name_b)


def image(path: str | Path, relative_to: str | Path, caption: str = "") -> str:
    """A markdown image link, relative to the report's folder."""
    rel = os.path.relpath(Path(path), Path(relative_to))
    return f"![{caption or Path(path).stem}]({Path(rel).as_posix()})"


def render(title: str, sections: Sequence[tuple[str, str]], intro: str = "") -> str:
    """The report: a title, an optional intro paragraph, then ``## heading`` + body per section."""
    parts = [f"# {title}", ""]
    if intro:
        parts += [intro, ""]
    for heading, body in sections:
        parts += [f"## {heading}", "", body.rstrip(), ""]
    return "\n".join(parts)


def _pct(value) -> str:
    return "-" if value is None or math.isnan(float(value)) else f"{100.0 * float(value):.1f}"


def _num(value) -> str:
    return "-" if value is None or math.isnan(float(value)) else f"{float(value):.3f}"
