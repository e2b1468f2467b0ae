"""``dgfusion compare RUN_A RUN_B``: two evaluation runs side by side, with the differences.

A run is a metrics JSON file or a folder holding one: the devkit summary that
``dgfusion evaluate`` writes (``metrics_summary.json``) and/or the breakdown
(``breakdown.json``, :mod:`dgfusion.evaluation.breakdown`). The table has one
row per metric found in both runs and a ``+`` column ``B - A``, like the paper's
"+" rows: scores (mAP, NDS, AP, recall) in %, TP errors in their units.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

RUN_FILES: tuple[str, ...] = ("metrics_summary.json", "breakdown.json")
TP_NAMES = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}


@dataclass(frozen=True)
class Metric:
    """One comparable number; ``score`` metrics are shown in % (higher is better)."""

    name: str
    value: float
    score: bool

    @property
    def shown(self) -> float:
        return 100.0 * self.value if self.score else self.value


def find_run_files(run: str | Path) -> list[Path]:
    """The metrics files of a run: the file itself, or the known files in (or below) a folder."""
    path = Path(run)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"compare: run {str(run)!r} is neither a metrics JSON file nor a folder")
    found = []
    for name in RUN_FILES:
        matches = sorted(path.rglob(name), key=lambda p: (len(p.parts), str(p)))
        if matches:
            found.append(matches[0])
    if not found:
        raise FileNotFoundError(f"compare: no {' or '.join(RUN_FILES)} in {path}")
    return found


def load_metrics(run: str | Path) -> dict[str, Metric]:
    """All metrics of a run, by display name, in reading order."""
    metrics: dict[str, Metric] = {}
    for path in find_run_files(run):
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"compare: {path} is not valid JSON ({exc})") from None
        metrics.update(flatten_metrics(data, source=str(path)))
    return metrics


def flatten_metrics(data: dict, source: str = "<data>") -> dict[str, Metric]:
    """Recognises a devkit summary (``mean_ap``, ``nd_score``) or a breakdown (``subsets``)."""
    if not isinstance(data, dict):
        raise ValueError(f"compare: {source} does not hold a JSON object")
    out: dict[str, Metric] = {}
    if "mean_ap" in data and "nd_score" in data:
        out["mAP"] = Metric("mAP", float(data["mean_ap"]), True)
        out["NDS"] = Metric("NDS", float(data["nd_score"]), True)
        for key, value in data.get("tp_errors", {}).items():
            name = TP_NAMES.get(key, key)
            out[name] = Metric(name, float(value), False)
        for cls, value in data.get("mean_dist_aps", {}).items():
            out[f"AP {cls}"] = Metric(f"AP {cls}", float(value), True)
    elif "subsets" in data:
        for row in data["subsets"]:
            label = row["name"]
            for key in ("mAP", "NDS"):
                out[f"{label} {key}"] = Metric(f"{label} {key}", float(row[key]), True)
            for t, value in row.get("recall", {}).get("recall", {}).items():
                out[f"{label} R@{t}"] = Metric(f"{label} R@{t}", float(value), True)
    else:
        raise ValueError(f"compare: {source} is neither a devkit metrics summary nor a breakdown")
    return out


@dataclass(frozen=True)
class Row:
    """One line of the comparison, in display units (scores in %)."""

    name: str
    a: float
    b: float
    score: bool

    @property
    def diff(self) -> float:
        return self.b - self.a


def compare_metrics(a: dict[str, Metric], b: dict[str, Metric]) -> list[Row]:
    """A row per metric of either run, in ``a``'s order then ``b``'s; a run without it shows NaN ("-")."""
    nan = math.nan
    rows = [Row(name, ma.shown, b[name].shown if name in b else nan, ma.score) for name, ma in a.items()]
    return rows + [Row(name, nan, mb.shown, mb.score) for name, mb in b.items() if name not in a]


def format_table(rows: list[Row], name_a: str, name_b: str) -> str:
    """A markdown table: metric, A, B and the signed difference ``B - A``."""
    lines = [f"| Metric | {name_a} | {name_b} | + |", "|---|---|---|---|"]
    for row in rows:
        digits = 1 if row.score else 3
        lines.append(
            f"| {row.name} | {_num(row.a, digits)} | {_num(row.b, digits)} | {_num(row.diff, digits, signed=True)} |"
        )
    return "\n".join(lines)


def compare_runs(run_a: str | Path, run_b: str | Path) -> list[Row]:
    """The rows of :func:`compare_metrics` for two runs (see :func:`load_metrics`); ``ValueError`` when they share no metric."""
    metrics_a, metrics_b = load_metrics(run_a), load_metrics(run_b)
    if not metrics_a.keys() & metrics_b.keys():
        raise ValueError(f"compare: {run_a} and {run_b} have no metric in common")
    return compare_metrics(metrics_a, metrics_b)


def rows_to_json(rows: list[Row]) -> list[dict]:
    """``[{"metric", "a", "b", "diff", "percent"}]``; a metric missing from a run is ``null`` (strict JSON has no NaN)."""
    known = lambda v: None if math.isnan(v) else v  # noqa: E731
    return [{"metric": r.name, "a": known(r.a), "b": known(r.b), "diff": known(r.diff), "percent": r.score} for r in rows]


def _num(value: float, digits: int, signed: bool = False) -> str:
    if math.isnan(value):
        return "-"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"
