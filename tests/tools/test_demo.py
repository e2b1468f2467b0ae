"""The demo end to end with the quick settings: data, both trainings, evaluation, profile, pictures, report."""

from __future__ import annotations

import json
import re

import pytest

from dgfusion.cli import main


@pytest.mark.slow
def test_quick_demo_writes_the_report(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert re.findall(r"^\[(\d)/7\]", printed, flags=re.M) == [str(k) for k in range(1, 8)]
    report = (out / "report.md").read_text()
    for heading in ("nuScenes metrics", "hard-instance breakdown", "recall at 3D IoU", "Latency per component"):
        assert heading in report
    # Every picture the report links exists and is a PNG.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert {"pictures/curves.png", "pictures/dgfusion_small_bev.png", "pictures/bevfusion_small_cameras.png"} <= set(links)
    for link in links:
        assert (out / link).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", link
    # Both evaluations went through the devkit and the breakdown, with the synthetic hardness rows.
    for name in ("bevfusion_small", "dgfusion_small"):
        breakdown = json.loads((out / "eval" / name / "breakdown.json").read_text())
        names = [row["name"] for row in breakdown["subsets"]]
        assert names[0] == "all" and "hardness lidar_hard" in names
        assert breakdown["subsets"][0]["num_gt"] > 0
        assert (out / "eval" / name / "metrics_summary.json").is_file()
        steps = [json.loads(line) for line in (out / "work" / name / "log.jsonl").read_text().splitlines()]
        assert max(r["step"] for r in steps if r.get("kind") == "step") == 2
        # stage 2 started from stage 1: its LiDAR encoder, BEV backbone and head loaded, the camera side new
        (init,) = [r for r in steps if r.get("kind") == "init"]
        assert init["source"].endswith(".pth") and "transfusion_l_small" in init["source"]
        for module in ("lidar_encoder", "bev_backbone", "head"):
            assert init["modules"][module]["loaded"] > 0 and init["modules"][module]["new"] == 0, module
        assert init["modules"]["camera_encoder"]["loaded"] == 0
        # Two chunks of one step, and only the newest checkpoint kept beside the latest.pth link.
        kept = sorted(p.name for p in (out / "work" / name).glob("*.pth"))
        assert kept == ["latest.pth", "step_2.pth"], kept
    stage1 = [json.loads(line) for line in (out / "work" / "transfusion_l_small" / "log.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in stage1 if r.get("kind") == "step") == 2
    assert "DGFusion's instance modules on val" in report and "| EIP |" in report
    profile = json.loads((out / "profile" / "profile.json").read_text())
    assert profile["ratio"] > 0 and profile["models"]["dgfusion"]["stages_ms"]["ifg"] > 0
    # The runs compare with the command the report suggests.
    assert main(["compare", str(out / "eval" / "bevfusion_small"), str(out / "eval" / "dgfusion_small")]) == 0
    assert "| mAP |" in capsys.readouterr().out


@pytest.mark.parametrize("budget", ["-5", "0", "nan"])
def test_time_budget_must_be_positive(budget, tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quick", "--time-budget", budget]) == 2
    assert "--time-budget must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


def test_sizes_given_with_quick_are_kept():
    import argparse

    from dgfusion.commands.demo import configure_parser, settings_from
    from dgfusion.tools.demo import DemoSettings

    parser = argparse.ArgumentParser()
    configure_parser(parser)
    quick, full = DemoSettings.quick(), DemoSettings()
    s = settings_from(parser.parse_args(["--quick", "--scenes", "3"]))
    assert (s.scenes, s.steps, s.samples_per_scene) == (3, quick.steps, quick.samples_per_scene)
    s = settings_from(parser.parse_args(["--steps", "7", "--time-budget", "60"]))
    assert (s.steps, s.scenes, s.time_budget) == (7, full.scenes, 60.0)


def test_stage_two_configs_take_the_study_settings():
    # the demo's DGFusion uses the thresholds and camera depth hints chosen on the study's dev set,
    # its BEVFusion the same camera; stage 1 has no camera to change
    from dgfusion.configs import get_config
    from dgfusion.tools.demo import DemoSettings, _demo_config

    s = DemoSettings()
    dg = _demo_config(get_config("dgfusion_small"), s)
    assert (dg.dgfusion.gamma, dg.dgfusion.eta, dg.camera.use_depth_hints) == (s.gamma, s.eta, True)
    assert _demo_config(get_config("bevfusion_small"), s).camera.use_depth_hints is True
    assert _demo_config(get_config("transfusion_l_small"), s).camera is None
    off = _demo_config(get_config("bevfusion_small"), DemoSettings(depth_hints=False))
    assert off.camera.use_depth_hints is False
