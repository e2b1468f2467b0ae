"""``dgfusion compare`` on two fabricated runs."""

from __future__ import annotations

import json
import math

import pytest

from dgfusion.cli import main
from dgfusion.evaluation.compare import compare_metrics, load_metrics


def _summary(mean_ap, nds, ate, car_ap):
    return {
        "mean_ap": mean_ap,
        "nd_score": nds,
        "tp_errors": {"trans_err": ate, "scale_err": 0.25},
        "mean_dist_aps": {"car": car_ap, "pedestrian": 0.5},
    }


def _breakdown(near_map, recall_05):
    row = {"name": "distance 0-20 m", "mAP": near_map, "NDS": 0.6, "recall": {"recall": {"0.5": recall_05}}}
    return {"subsets": [row], "masking_note": "", "recall_thresholds": [0.5]}


@pytest.fixture()
def runs(tmp_path):
    a = tmp_path / "bevfusion" / "eval"
    b = tmp_path / "dgfusion" / "eval"
    for folder, summary, breakdown in (
        (a, _summary(0.685, 0.714, 0.30, 0.80), _breakdown(0.795, 0.595)),
        (b, _summary(0.692, 0.718, 0.28, 0.81), _breakdown(0.798, 0.609)),
    ):
        folder.mkdir(parents=True)
        (folder / "metrics_summary.json").write_text(json.dumps(summary))
        (folder / "breakdown.json").write_text(json.dumps(breakdown))
    return tmp_path / "bevfusion", tmp_path / "dgfusion"


def test_rows_are_b_minus_a_in_percent(runs):
    rows = {r.name: r for r in compare_metrics(load_metrics(runs[0]), load_metrics(runs[1]))}
    assert rows["mAP"].a == pytest.approx(68.5) and rows["mAP"].diff == pytest.approx(0.7)
    assert rows["NDS"].diff == pytest.approx(0.4)
    assert rows["mATE"].diff == pytest.approx(-0.02)  # errors keep their unit
    assert rows["AP car"].diff == pytest.approx(1.0)
    assert rows["AP pedestrian"].diff == pytest.approx(0.0)
    assert rows["distance 0-20 m mAP"].diff == pytest.approx(0.3)
    assert rows["distance 0-20 m R@0.5"].diff == pytest.approx(1.4)


def test_command_prints_and_writes(runs, tmp_path, capsys):
    out = tmp_path / "cmp.md"
    js = tmp_path / "cmp.json"
    code = main(["compare", str(runs[0]), str(runs[1]), "--names", "BEVFusion", "DGFusion",
                 "--out", str(out), "--json", str(js)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| Metric | BEVFusion | DGFusion | + |" in printed
    assert "| mAP | 68.5 | 69.2 | +0.7 |" in printed
    assert "| mATE | 0.300 | 0.280 | -0.020 |" in printed
    assert out.read_text().strip() == printed.strip()
    assert {r["metric"] for r in json.loads(js.read_text())} >= {"mAP", "distance 0-20 m R@0.5"}


def test_single_files_and_bad_runs(runs, tmp_path):
    a = load_metrics(runs[0] / "eval" / "metrics_summary.json")
    assert "mAP" in a and "distance 0-20 m mAP" not in a
    with pytest.raises(FileNotFoundError, match="neither"):
        load_metrics(tmp_path / "missing")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"loss": 1.0}))
    with pytest.raises(ValueError, match="neither a devkit metrics summary nor a breakdown"):
        load_metrics(bad)


def test_a_metric_of_one_run_only_shows_a_dash(runs):
    a, b = load_metrics(runs[0]), load_metrics(runs[1])
    del b["AP car"]
    rows = {r.name: r for r in compare_metrics(a, b)}
    assert rows["AP car"].a == pytest.approx(80.0)
    assert math.isnan(rows["AP car"].b) and math.isnan(rows["AP car"].diff)
    assert list(rows) == list(a)  # a's order; nothing dropped


def test_report_tables_take_classes_and_thresholds_of_either_run():
    from dgfusion.evaluation.report import per_class_table, recall_comparison

    table = per_class_table({"A": {"mean_dist_aps": {"car": 0.5}}, "B": {"mean_dist_aps": {"car": 0.6, "bus": 0.2}}})
    assert "| bus | - | 20.0 |" in table
    ra = {"name": "all", "mask": "none", "num_gt": 3, "recall": {"recall": {"0.5": 0.5, "0.7": 0.25}}}
    rb = {**ra, "recall": {"recall": {"0.5": 0.75}}}
    table = recall_comparison({"subsets": [ra]}, {"subsets": [rb]}, "A", "B")
    assert "| all (3 GT) | 0.5 | 50.0 | 75.0 | +25.0 |" in table and "| all (3 GT) | 0.7 | 25.0 | - | - |" in table
