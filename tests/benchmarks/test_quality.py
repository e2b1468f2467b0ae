"""``benchmarks/quality.py --quick``: the two-stage study runs end to end and is deterministic."""

from __future__ import annotations

import importlib.util
import json
import sys

import pytest

from conftest import REPO_ROOT


def _quality():
    spec = importlib.util.spec_from_file_location("quality", REPO_ROOT / "benchmarks" / "quality.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["quality"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_quick_study_reports_every_row_and_repeats_bit_for_bit(tmp_path):
    quality = _quality()
    first, second = tmp_path / "a", tmp_path / "b"
    assert quality.main(["--quick", "--seeds", "0", "--out", str(first)]) == 0
    data = first / "data"
    # the second run reads the first run's data: training, evaluation and report must repeat exactly
    assert quality.main(["--quick", "--seeds", "0", "--out", str(second), "--train-data", str(data / "train"),
                         "--dev-data", str(data / "dev"), "--eval-data", str(data / "eval"), "--eval-split", "train"]) == 0
    a, b = (json.loads((d / "quality.json").read_text()) for d in (first, second))
    assert a["summary"] == b["summary"]
    for name in ("bevfusion_seed0", "dgfusion_seed0"):
        results = [json.loads((d / "eval" / name / "results_nusc.json").read_text())["results"] for d in (first, second)]
        assert results[0] == results[1] and any(results[0].values())  # the same boxes and scores, and some boxes

    # the report says how long the study took, where, and how many trainings it reused
    for run, d in zip((a, b), (first, second)):
        assert run["run_time"]["trainings"] == 3 and run["run_time"]["reused"] == 0 and run["run_time"]["wall_min"] > 0
        assert "for 3 trainings, none reused" in (d / "report.md").read_text()
    assert quality.main(["--quick", "--seeds", "0", "--out", str(tmp_path / "c"), "--work", str(first)]) == 0
    assert json.loads((tmp_path / "c" / "quality.json").read_text())["run_time"]["reused"] == 3

    # ... and which samples it measured: every sample of the evaluated split
    splits = json.loads((data / "eval" / "splits.json").read_text())
    expected = len(splits["train"]) * splits["generator"]["samples_per_scene"]
    assert {r["samples"] for per in a["runs"].values() for r in per.values()} == {expected}
    assert f"the `train` split of the eval set, {expected} samples" in (first / "report.md").read_text()

    summary = a["summary"]
    assert set(summary) == {"BEVFusion", "DGFusion"}
    rows = summary["DGFusion"]
    for row in ("mAP", "NDS", "mAP hardness lidar_hard", "mAP hardness camera_hard", "mAP hardness easy",
                "mAP distance 40+ m", "recall @ IoU 0.5", "activity: eip_nonempty", "activity: l_hip_mean"):
        assert row in rows, row
    assert not any(r.startswith("activity") for r in summary["BEVFusion"])  # no instance modules
    report = (first / "report.md").read_text()
    assert "| mAP hardness lidar_hard |" in report and "## Per seed" in report
    assert (first / "map_by_subset.png").stat().st_size > 0


def test_ablations_add_the_papers_table_8_rows():
    quality = _quality()
    s = quality.StudySettings(ablate=("pgie", "igpe"))
    names = [v.name for v in quality.variants(s)]
    assert names == ["BEVFusion", "DGFusion", "DGFusion w/o PGIE", "DGFusion w/o IGPE", "DGFusion w/o PGIE, IGPE"]
    both = quality.variants(s)[-1].overrides["dgfusion"]
    assert both["use_pgie"] is False and both["use_igpe"] is False and both["gamma"] == s.gamma


def test_spread_and_mean_over_seeds():
    quality = _quality()
    stats = quality._stats([0.1, 0.3, 0.2])
    assert stats["mean"] == pytest.approx(0.2) and stats["spread"] == pytest.approx(0.2)
    assert stats["std"] == pytest.approx((2 * 0.01 / 3) ** 0.5)
