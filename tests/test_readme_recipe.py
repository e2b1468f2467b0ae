"""The README's paper reproduction runs: its ``_small`` command sequence, end to end on tiny
synthetic data (each command as written, with options that shorten it appended)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import torch

from dgfusion import cli

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
SECTION = README.split("## Paper reproduction")[1].split("\n## ")[0]

# What makes the run tiny: 2 scenes of 2 keyframes, sparse scans, 2 steps of batch 1 per stage.
SHORTER = {
    "make-dataset": ["--scenes", "2", "--samples-per-scene", "2", "--objects-per-scene", "20", "--azimuth-steps", "540",
                     "--sweep-azimuth-steps", "180", "--quiet"],
    "train": ["--max-steps", "2", "--batch-size", "1", "--device", "cpu", "--workers", "0", "--no-progress"],
    "evaluate": ["--device", "cpu", "--no-progress"],
    "create-gt-database": ["--no-progress"],
}  # fmt: skip


def _blocks() -> list[list[str]]:
    """The indented command blocks of the section, each a list of command lines."""
    blocks, current = [], []
    for line in SECTION.splitlines():
        if line.startswith("    "):
            current.append(line.strip())
        elif current:
            blocks.append(current)
            current = []
    return blocks + ([current] if current else [])


def test_the_paper_block_names_the_recipe_for_8_gpus():
    paper, small = _blocks()
    assert sum(line.startswith("torchrun --nproc_per_node 8 -m dgfusion train") for line in paper) == 3
    assert [line.split()[1] for line in paper if line.startswith("dgfusion")][:3] == ["create-infos", "create-infos", "create-gt-database"]
    init = [line for line in paper if "--init-from" in line]
    assert len(init) == 2 and len({line.split("--init-from")[1] for line in init}) == 1  # the same stage-1 checkpoint
    # the CPU block is the same sequence with the _small configs
    strip = lambda lines: [ln.replace("torchrun --nproc_per_node 8 -m ", "").split()[:2] for ln in lines]  # noqa: E731
    assert strip(paper) == strip(small[1:])


def test_small_sequence_runs_end_to_end(tmp_path, monkeypatch, capsys):
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)  # the README's relative paths land in tmp_path
    _, small = _blocks()
    for line in small:
        argv = shlex.split(line)
        assert argv[0] == "dgfusion", line
        if argv[1] == "make-dataset":  # drop the README's sizes for the tiny ones
            argv = argv[:3] + ["--seed", "0"]
        rc = cli.main(argv[1:] + SHORTER.get(argv[1], []))
        assert rc == 0, line
    out = capsys.readouterr().out
    # stage 2 logged its initialisation: the LiDAR side loaded, the camera side new
    for run in ("bevfusion", "dgfusion"):
        init = json.loads((tmp_path / "work" / run / "log.jsonl").read_text().splitlines()[0])
        assert init["kind"] == "init" and init["source"] == "work/transfusion_l/latest.pth"
        modules = init["modules"]
        assert {m for m, c in modules.items() if c["loaded"]} == {"lidar_encoder", "bev_backbone", "head"}
        assert all(modules[m]["new"] == 0 for m in ("lidar_encoder", "bev_backbone", "head"))
        assert modules["camera_encoder"]["loaded"] == 0 and modules["camera_encoder"]["new"] > 0
    assert "init from work/transfusion_l/latest.pth" in out
    steps = [json.loads(line) for line in (tmp_path / "work" / "dgfusion" / "log.jsonl").read_text().splitlines()[1:]]
    assert all("eip_nonempty" in r["instances"] for r in steps if r["kind"] == "step")
    metrics = json.loads((tmp_path / "eval" / "dgfusion" / "metrics.json").read_text())
    activity = metrics["instance_activity"]
    assert activity["samples"] == metrics["num_samples"] and 0.0 <= activity["eip_nonempty"] <= 1.0
    assert "instance_activity" not in json.loads((tmp_path / "eval" / "bevfusion" / "metrics.json").read_text())
    assert "mAP" in out and "NDS" in out  # compare printed its table
    assert (tmp_path / "data" / "syn" / "dgfusion_gt_database_train" / "meta.json").is_file()  # stage 1's GT-sampling


def test_lidar_only_checkpoint_predicts_profiles_and_draws(tmp_path, capsys):
    """The other commands take a TransFusion-L: predict, profile (alone, no baseline), visualize (no cameras)."""
    from dgfusion.config import get_config
    from dgfusion.data.synthetic import make_dataset
    from dgfusion.engine.data import build_dataset
    from dgfusion.engine.train import fit
    from dgfusion.models import build_detector

    torch.set_num_threads(1)
    root = make_dataset(tmp_path / "data", scenes=2, samples_per_scene=2, seed=1, objects_per_scene=10, azimuth_steps=360,
                        sweep_azimuth_steps=120, progress=False)  # fmt: skip
    cfg = get_config("transfusion_l_small")
    cfg.data.gt_sampling.enabled = False
    cfg.train.max_steps, cfg.train.batch_size, cfg.data.num_workers = 1, 1, 0
    result = fit(build_detector(cfg), build_dataset(cfg, root, None, "train", True), cfg, tmp_path / "work", progress=False)
    ckpt = str(result.checkpoint)
    common = ["--data-root", str(root), "--device", "cpu"]
    assert cli.main(["predict", "transfusion_l_small", ckpt, *common, "--out", str(tmp_path / "pred.json")]) == 0
    assert len(json.loads((tmp_path / "pred.json").read_text())) == 2  # the val split's 2 keyframes
    assert cli.main(["profile", "transfusion_l_small", "--checkpoint", ckpt, *common, "--repeats", "1", "--warmup", "0",
                     "--out", str(tmp_path / "prof")]) == 0  # fmt: skip
    prof = json.loads((tmp_path / "prof" / "profile.json").read_text())
    (stages,) = [m["stages_ms"] for m in prof["models"].values()]
    assert {"lidar_encoder", "bev_backbone", "head"} <= set(stages) and "camera_encoder" not in stages
    assert cli.main(["visualize", "transfusion_l_small", ckpt, *common, "--out", str(tmp_path / "vis")]) == 0
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == ["bev.png"]
