"""End to end on a tiny synthetic dataset: GT through the export path, the CLI, and its error messages."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import dgfusion
from dgfusion import cli
from dgfusion.data.infos import create_infos
from dgfusion.data.synthetic import make_dataset
from dgfusion.evaluation.nuscenes import export_results, load_nusc, make_detection_eval, run_detection_eval, write_results
from dgfusion.structures import Detections

COMMON = ["--device", "cpu", "--workers", "0", "--no-progress"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("syn") / "data"
    # 2 scenes: scene-0061 (mini_train) and scene-0103 (mini_val), 2 keyframes each
    return make_dataset(
        root, scenes=2, samples_per_scene=2, seed=5, image_size=(64, 176), objects_per_scene=20,
        azimuth_steps=540, sweep_azimuth_steps=180,
    )  # fmt: skip


@pytest.fixture(scope="module")
def trained(data_root, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("work")
    rc = cli.main(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(work),
                   "--max-steps", "2", "--epochs", "1", "--batch-size", "1", *COMMON])  # fmt: skip
    assert rc == 0
    return work


def test_ground_truth_as_predictions_scores_map_one(data_root, tmp_path):
    """Our LiDAR-frame GT -> export (LiDAR -> ego -> global) -> results JSON -> devkit: a perfect score."""
    records = create_infos(data_root, "v1.0-mini", "val")
    dets = []
    for r in records:
        # the devkit evaluates GT boxes of the 10 classes with at least one point
        keep = (r["gt_labels"] >= 0) & r["valid_flag"]
        dets.append(Detections(torch.from_numpy(r["gt_boxes"][keep]), torch.ones(int(keep.sum())), torch.from_numpy(r["gt_labels"][keep])))
    assert sum(len(d) for d in dets) > 10
    path = write_results(export_results(dets, records), tmp_path / "gt.json")
    nusc = load_nusc(data_root)
    summary = run_detection_eval(nusc, path, "mini_val", tmp_path / "eval")
    assert summary["mean_ap"] == pytest.approx(1.0)
    for err in ("trans_err", "scale_err", "orient_err", "vel_err"):
        assert summary["tp_errors"][err] == pytest.approx(0.0, abs=1e-6), err
    assert (tmp_path / "eval" / "metrics_summary.json").is_file()
    # Restricted to one sample, whose results alone are in the file: a class the sample has scores AP 1,
    # a class it lacks AP 0 (the devkit averages mAP over all 10 classes).
    one = records[0]["token"]
    path = write_results(export_results(dets[:1], records[:1]), tmp_path / "one.json")
    evaluator = make_detection_eval(nusc, path, "mini_val", tmp_path / "eval_one", sample_tokens=[one])
    assert evaluator.sample_tokens == [one] and evaluator.gt_boxes.sample_tokens == [one]
    present = {b.detection_name for b in evaluator.gt_boxes.all}
    assert len(present) >= 3
    metrics, _ = evaluator.evaluate()
    aps = metrics.serialize()["mean_dist_aps"]
    assert {k for k, v in aps.items() if v == pytest.approx(1.0)} == present
    assert all(v == 0.0 for k, v in aps.items() if k not in present)
    # Dropping half of that sample's boxes loses recall: the mAP falls.
    half = Detections(dets[0].boxes[::2], dets[0].scores[::2], dets[0].labels[::2])
    path = write_results(export_results([half], records[:1]), tmp_path / "half.json")
    summary = run_detection_eval(nusc, path, "mini_val", tmp_path / "eval_half", sample_tokens=[one])
    assert summary["mean_ap"] < 0.9 * len(present) / 10


def test_train_evaluate_predict_commands(trained, data_root, tmp_path, capsys, monkeypatch):
    # evaluate and predict must run inference alike (the same autocast dtype on CUDA).
    import dgfusion.engine.evaluate as evaluate_module

    amp_dtypes, real_inference = [], evaluate_module.run_inference

    def recording(*args, **kwargs):
        amp_dtypes.append(kwargs.get("amp_dtype"))
        return real_inference(*args, **kwargs)

    monkeypatch.setattr(evaluate_module, "run_inference", recording)
    assert os.path.realpath(trained / "latest.pth").endswith("step_2.pth")
    records = [json.loads(x) for x in (trained / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"][-1] == 2
    assert all(np.isfinite(r["loss"]) for r in records if r["kind"] == "step")

    out = tmp_path / "eval"
    rc = cli.main(["evaluate", "bevfusion_small", str(trained / "latest.pth"), "--data-root", str(data_root),
                   "--out", str(out), "--device", "cpu", "--no-progress"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mAP:" in printed and "NDS:" in printed and "Per-class results:" in printed and "mATE" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"mean_ap", "nd_score", "tp_errors", "mean_dist_aps", "label_tp_errors"} <= set(metrics)
    results = json.loads((out / "results_nusc.json").read_text())
    val_tokens = [r["token"] for r in create_infos(data_root, "v1.0-mini", "val")]
    assert sorted(results["results"]) == sorted(val_tokens)
    assert results["meta"]["use_camera"] and results["meta"]["use_lidar"]

    pred = tmp_path / "pred.json"
    rc = cli.main(["predict", "bevfusion_small", str(trained / "latest.pth"), "--data-root", str(data_root),
                   "--samples", val_tokens[1], "--out", str(pred), "--device", "cpu"])  # fmt: skip
    assert rc == 0
    boxes = json.loads(pred.read_text())
    assert amp_dtypes == [torch.float16, torch.float16]  # bevfusion_small trains with fp16 autocast
    assert list(boxes) == [val_tokens[1]]
    entry = boxes[val_tokens[1]]
    assert len(entry["boxes"]) == len(entry["scores"]) == len(entry["names"])
    assert all(len(b) == 9 for b in entry["boxes"])
    # predict returns LiDAR-frame boxes: the same boxes the results JSON has in the global frame
    glob = results["results"][val_tokens[1]]
    if glob:
        top = int(np.argmax(entry["scores"]))
        assert max(b["detection_score"] for b in glob) == pytest.approx(entry["scores"][top], rel=1e-5)


def _fails(argv, capsys) -> str:
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    return err


def test_bad_config_is_one_clean_line(tmp_path, data_root, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: bevfusion_small\ntrain:\n  lr_typo: 0.1\n")
    err = _fails(["train", str(bad), "--data-root", str(data_root), "--work-dir", str(tmp_path / "w"), *COMMON], capsys)
    assert "unknown key 'train.lr_typo'" in err
    bad.write_text("base: bevfusion_small\ntrain:\n  epochs: many\n")
    err = _fails(["train", str(bad), "--data-root", str(data_root), "--work-dir", str(tmp_path / "w"), *COMMON], capsys)
    assert "train.epochs expected an integer" in err
    err = _fails(["train", "no_such_config", "--data-root", str(data_root), "--work-dir", str(tmp_path / "w")], capsys)
    assert "'no_such_config'" in err


def test_data_root_without_infos_names_the_path(tmp_path, capsys):
    empty = tmp_path / "empty_root"
    empty.mkdir()
    err = _fails(["train", "bevfusion_small", "--data-root", str(empty), "--work-dir", str(tmp_path / "w"), *COMMON], capsys)
    assert str(empty) in err and "dgfusion_infos_train.pkl" in err and "no nuScenes tables" in err
    err = _fails(["train", "bevfusion_small", "--data-root", str(empty), "--infos", str(tmp_path / "x.pkl"),
                  "--work-dir", str(tmp_path / "w"), *COMMON], capsys)  # fmt: skip
    assert "x.pkl does not exist" in err
    err = _fails(["train", "bevfusion_small", "--data-root", str(empty), "--infos", str(empty),
                  "--work-dir", str(tmp_path / "w"), *COMMON], capsys)  # fmt: skip
    assert f"--infos: info file {empty} is a folder, not a file" in err
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    err = _fails(["train", "bevfusion_small", "--data-root", str(a_file), "--work-dir", str(tmp_path / "w"), *COMMON], capsys)
    assert f"--data-root: {a_file} is a file, not a folder" in err


def test_checkpoint_errors_name_file_and_keys(trained, data_root, tmp_path, capsys):
    err = _fails(["evaluate", "dgfusion_small", str(trained / "latest.pth"), "--data-root", str(data_root)], capsys)
    assert "config 'bevfusion_small'" in err and "'dgfusion_small'" in err and "missing keys: " in err
    err = _fails(["evaluate", "bevfusion_small", str(tmp_path / "none.pth"), "--data-root", str(data_root)], capsys)
    assert "none.pth does not exist" in err
    err = _fails(["evaluate", "bevfusion_small", str(tmp_path), "--data-root", str(data_root)], capsys)
    assert f"checkpoint {tmp_path} is a folder, not a file" in err
    err = _fails(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(tmp_path / "fresh"),
                  "--resume", *COMMON], capsys)  # fmt: skip
    assert "latest.pth does not exist" in err


def test_every_command_reports_user_errors_in_one_line(tmp_path, data_root, capsys):
    # Commands without their own checks (make-dataset, create-infos, compare) and OS
    # errors (an output path that is a file) go through the same one-line handler.
    err = _fails(["make-dataset", str(tmp_path / "d"), "--scenes", "0", "--quiet"], capsys)
    assert err.startswith("dgfusion make-dataset: error: ") and "scenes" in err and err.count("\n") == 1
    err = _fails(["create-infos", "--data-root", str(tmp_path / "nope"), "--version", "v1.0-mini",
                  "--out", str(tmp_path / "i.pkl")], capsys)  # fmt: skip
    assert err.startswith("dgfusion create-infos: error: ") and "nope" in err
    err = _fails(["compare", str(tmp_path / "run_a"), str(tmp_path / "run_b")], capsys)
    assert err.startswith("dgfusion compare: error: ") and "run_a" in err
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    err = _fails(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(a_file / "w"), *COMMON], capsys)
    assert err.startswith("dgfusion train: error: ") and "a_file" in err


@pytest.mark.parametrize("option", [["--batch-size", "0"], ["--batch-size", "-1"], ["--epochs", "-1"], ["--max-steps", "0"],
                                    ["--workers", "-1"], ["--stop-at-step", "0"], ["--stop-at-step", "-1"]])
def test_train_counts_are_checked_first(option, data_root, tmp_path, capsys):
    work = tmp_path / "w"
    err = _fails(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(work), *COMMON, *option], capsys)
    assert f"{option[0]} must be >= " in err and f"got {option[1]}" in err
    assert not work.exists()


def test_train_refuses_a_work_dir_with_a_run(trained, data_root, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in trained.iterdir()}
    err = _fails(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(trained), *COMMON], capsys)
    assert "already holds a run" in err and "--resume" in err and "--overwrite" in err
    assert {p.name: p.stat().st_mtime_ns for p in trained.iterdir()} == before


def test_inference_options_are_checked_first(trained, data_root, tmp_path, capsys, monkeypatch):
    ckpt = str(trained / "latest.pth")
    out = tmp_path / "eval"
    err = _fails(["evaluate", "bevfusion_small", ckpt, "--data-root", str(data_root), "--batch-size", "0", "--out", str(out)], capsys)
    assert "--batch-size must be >= 1, got 0" in err
    err = _fails(["evaluate", "bevfusion_small", ckpt, "--data-root", str(data_root), "--workers", "-1", "--out", str(out)], capsys)
    assert "--workers must be >= 0, got -1" in err
    assert not out.exists()
    for value in ("nan", "-1", "2"):
        err = _fails(["predict", "bevfusion_small", ckpt, "--data-root", str(data_root), "--score-threshold", value], capsys)
        assert "--score-threshold must be in [0, 1]" in err
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    err = _fails(["predict", "bevfusion_small", ckpt, "--data-root", str(data_root), "--device", "cuda"], capsys)
    assert "CUDA is not available" in err


def test_non_finite_loss_stops_the_command(data_root, tmp_path, capsys, monkeypatch):
    import dgfusion.models

    real = dgfusion.models.build_detector

    def poisoned(cfg):
        model = real(cfg)
        forward = model.forward

        def nan_forward(batch):
            out = forward(batch)
            return {k: v * float("nan") for k, v in out.items()} if model.training else out

        model.forward = nan_forward
        return model

    monkeypatch.setattr(dgfusion.models, "build_detector", poisoned)
    work = tmp_path / "w"
    err = _fails(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(work),
                  "--max-steps", "2", "--batch-size", "1", *COMMON], capsys)  # fmt: skip
    assert "non-finite loss at step 1" in err and "no checkpoint was written" in err
    assert not list(work.glob("*.pth"))


@pytest.mark.slow
def test_torchrun_two_processes_on_cpu(data_root, tmp_path):
    """The same ``dgfusion train`` command under ``torchrun``: gloo DDP, rank 0 writes one checkpoint."""
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.skip("torchrun not installed")
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    work = tmp_path / "ddp"
    # The dgfusion this test imported (a source tree or an installed wheel), wherever it lies.
    path = os.pathsep.join(filter(None, [str(Path(dgfusion.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    proc = subprocess.run(
        [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "dgfusion", "train", "bevfusion_small",
         "--data-root", str(data_root), "--work-dir", str(work), "--max-steps", "2", "--batch-size", "1", *COMMON],
        capture_output=True, text=True, env=env, timeout=170,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("trained 2 steps") == 1  # rank 0 reports
    ckpt = torch.load(work / "latest.pth", weights_only=True)
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2 and ckpt["step"] == 2
    assert sorted(p.name for p in work.glob("*.pth")) == ["latest.pth", "step_2.pth"]


@pytest.mark.slow
def test_resume_is_exact_for_the_real_detector(trained, data_root, tmp_path):
    """bevfusion_small (augmentation, CBGS, random sweeps): 1 step + --resume + 1 step == the 2 straight steps of
    ``trained``, bit for bit."""
    args = ["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(tmp_path),
            "--max-steps", "2", "--epochs", "1", "--batch-size", "1", *COMMON]  # fmt: skip
    assert cli.main([*args, "--stop-at-step", "1"]) == 0
    assert cli.main([*args, "--resume"]) == 0
    a = torch.load(trained / "step_2.pth", weights_only=True)
    b = torch.load(tmp_path / "latest.pth", weights_only=True)
    assert a["step"] == b["step"] == 2
    assert [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])] == []
    assert torch.equal(a["optimizer"]["state"][0]["exp_avg"], b["optimizer"]["state"][0]["exp_avg"])
