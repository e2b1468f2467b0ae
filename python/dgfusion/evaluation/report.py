"""Markdown reports: metric tables of several runs, side-by-side breakdowns, pictures.

Used by ``dgfusion demo`` to write ``report.md``; the pieces are plain functions
so a user can assemble a report of their own runs.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping, Sequence

from dgfusion.evaluation.breakdown import MASK_WORDS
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
    classes = list(dict.fromkeys(c for summary in summaries.values() for c in summary.get("mean_dist_aps", {})))
    lines = ["| Class | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for cls in classes:
        lines.append(f"| {cls} | " + " | ".join(_pct(summaries[n]["mean_dist_aps"].get(cls)) for n in names) + " |")
    return "\n".join(lines)


def comparison_table(run_a: Mapping, run_b: Mapping, name_a: str, name_b: str) -> str:
    """``B - A`` of two metric JSONs (devkit summaries or breakdowns), as ``dgfusion compare`` prints it."""
    rows = compare_metrics(flatten_metrics(dict(run_a)), flatten_metrics(dict(run_b)))
    return format_table(rows, name_a, name_b)


def breakdown_comparison(run_a: Mapping, run_b: Mapping, name_a: str, name_b: str) -> str:
    """The paper's robustness table for two breakdowns: mAP and NDS per subset (in %), with ``+`` = B - A."""
    rows_b = {row["name"]: row for row in run_b["subsets"]}
    head = f"| Subset | Masked | {name_a} mAP | {name_b} mAP | + | {name_a} NDS | {name_b} NDS | + |"
    lines = [head, "|" + "---|" * 8]
    for ra in run_a["subsets"]:
        rb = rows_b.get(ra["name"])
        if rb is None:
            continue
        cells = [ra["name"], MASK_WORDS[ra["mask"]]]
        for key in ("mAP", "NDS"):
            cells += [_pct(ra[key]), _pct(rb[key]), _signed_pct(rb[key] - ra[key])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def recall_comparison(run_a: Mapping, run_b: Mapping, name_a: str, name_b: str, subsets: Sequence[str] | None = None) -> str:
    """Recall at each IoU threshold (in %) of two breakdowns, for ``subsets`` (default: every GT-masked row and "all")."""
    rows_b = {row["name"]: row for row in run_b["subsets"]}
    wanted = [r for r in run_a["subsets"] if (r["name"] in subsets if subsets else r["mask"] in ("none", "gt"))]
    lines = [f"| Subset | IoU > | {name_a} | {name_b} | + |", "|---|---|---|---|---|"]
    for ra in wanted:
        rb = rows_b.get(ra["name"])
        if rb is None:
            continue
        for t, va in ra["recall"]["recall"].items():
            vb = rb["recall"]["recall"].get(t)  # None ("-") when B used other thresholds
            lines.append(f"| {ra['name']} ({ra['num_gt']} GT) | {t} | {_pct(va)} | {_pct(vb)} | {_signed_pct(None if vb is None else vb - va)} |")
    return "\n".join(lines)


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


def _signed_pct(value) -> str:
    return "-" if value is None or math.isnan(float(value)) else f"{100.0 * float(value):+.1f}"


def _num(value) -> str:
    return "-" if value is None or math.isnan(float(value)) else f"{float(value):.3f}"
