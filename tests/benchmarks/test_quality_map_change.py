"""``benchmarks/quality.py``'s report: the map-change rows of the instance-module activity in %."""

from __future__ import annotations

from test_quality import _quality


def test_map_change_rows_are_percentages_and_the_old_rows_stay():
    quality = _quality()
    run = {"mAP": 0.3, "NDS": 0.4,
           "subsets": {"all": {"mAP": 0.3, "mAP_present": 0.3, "num_gt": 10, "recall": {"0.5": 0.6}}},
           "activity": {"eip_nonempty": 0.68, "pgie_change": 0.0074, "pgie_near_gt_share": 0.15, "near_gt_cells": 0.031}}
    other = dict(run, activity={"eip_nonempty": 0.68, "pgie_change": 0.0054, "pgie_near_gt_share": 0.15,
                                "near_gt_cells": 0.031})  # fmt: skip
    summary = quality.summarise({"DGFusion": {0: run, 1: other}})
    result = {"settings": {"on": "eval", "seeds": [0, 1], "stage1_steps": 1, "stage1_lr": 1e-3, "stage2_steps": 1,
                           "stage2_lr": 1e-3, "gamma": 0.1, "eta": 0.1},
              "data": "toy", "settings_note": "note", "summary": summary, "runs": {}}  # fmt: skip
    report = quality.to_markdown(result, None)
    assert "| activity: pgie_change | 0.64% ± 0.10% |" in report
    assert "| activity: pgie_near_gt_share | 15.00% ± 0.00% |" in report
    assert "| activity: near_gt_cells | 3.10% ± 0.00% |" in report
    assert "| activity: eip_nonempty | 0.68 ± 0.00 |" in report  # per-sample rows as before
    assert "| recall @ IoU 0.5 | 60.0 ± 0.0 |" in report
