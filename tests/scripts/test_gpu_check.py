"""``scripts/gpu_check.sh --dry-run``: the GPU check's steps run on the CPU, CUDA-only ones skipped."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

SCRIPT = REPO_ROOT / "scripts" / "gpu_check.py"


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_dry_run_trains_evaluates_and_predicts_on_the_cpu(tmp_path):
    steps = "environment,gpu_tests,parity,train_small,evaluate,predict,profile"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--out", str(tmp_path), "--steps", "1",
                           "--only", steps, "--profile-config", "dgfusion_small"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    status = {k: v["status"] for k, v in report["steps"].items()}
    assert status == {"environment": "ok", "gpu_tests": "skipped", "parity": "skipped",
                      "train_small": "ok", "evaluate": "ok", "predict": "ok", "profile": "ok"}
    assert report["device"] == "cpu" and report["dry_run"] is True
    assert report["steps"]["train_small"]["steps"] == 1
    assert report["steps"]["predict"]["samples"] >= 1
    ours = report["steps"]["profile"]["ours_ms"]  # the paper's four figures read off the real profile
    assert all(ours[k] > 0 for k in ("BEVFusion", "DGFusion", "IFG", "DIPM")), ours
    assert report["steps"]["profile"]["ratio_dgfusion_over_bevfusion"] > 0


def test_a_failing_step_is_reported_and_the_exit_status_is_1(tmp_path, monkeypatch):
    mod = _module()

    def boom(ctx):
        raise ValueError("no such thing")

    monkeypatch.setattr(mod, "step_environment", boom)
    assert mod.main(["--dry-run", "--out", str(tmp_path), "--only", "environment,parity"]) == 1
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["steps"]["environment"]["status"] == "failed"
    assert "ValueError: no such thing" in report["steps"]["environment"]["error"]
    assert report["steps"]["parity"]["status"] == "skipped"


def test_profile_rows_are_the_papers_four_figures():
    """The four figures from the layout ``dgfusion profile --out`` writes (checked against a real file below)."""
    mod = _module()
    result = {"models": {"dgfusion": {"total_ms": 30.0, "rows_ms": {"Instance Match Modules - IFG": 4.0,
                                                                    "Instance Match Modules - DIPM": 0.5}},
                         "baseline": {"total_ms": 20.0, "rows_ms": {}}}}
    assert mod._paper_rows(result) == {"BEVFusion": 20.0, "DGFusion": 30.0, "IFG": 4.0, "DIPM": 0.5}
    assert mod._ratio(30.0, 20.0) == 1.5 and mod._ratio(None, 20.0) is None
