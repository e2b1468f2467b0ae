"""``dgfusion demo [--out DIR]``: the end-to-end demo, from data to a report.

1. make a small synthetic nuScenes-format dataset (both kinds of hard instance);
2. stage 1 of the paper's recipe: train the LiDAR-only ``transfusion_l_small`` (with
   GT-sampling, from its database of the training split);
3. stage 2: train ``bevfusion_small`` and ``dgfusion_small`` from that checkpoint
   (``--init-from``: LiDAR encoder, BEV backbone and head; same steps, same data);
4. evaluate both on its val split with the devkit, the hard-instance breakdown, recall
   and DGFusion's instance-module activity;
5. profile both (per-component latency, the trained weights, the same sample);
6. draw pictures (BEV, cameras, instance pairs, training curves);
7. write ``DIR/report.md`` with the tables and the pictures.

In stage 2 the two models train in alternating chunks of ``chunk_steps`` (each chunk
resumes the last checkpoint exactly, on the full schedule of ``steps``), so both always
have the same number of steps; when the next round would not fit the time budget
(``--time-budget``, default 9 minutes, minus a reserve for stages 4-7) training
stops early for both and the report says so. DGFusion runs with the demo's ``gamma``
and ``eta`` (0.1, far below the paper's 0.7: proposals of a model trained for minutes score
lower and overlap less), and the camera branch of both models takes LiDAR depth hints
(without them its BEV map does not learn depth in minutes, and no camera proposal meets a
LiDAR one), so its instance modules have pairs to work on; the report gives how often they had. The model numbers after so few steps show the pipeline
working, not the paper's accuracy. Each stage prints a ``[k/7]`` line with the elapsed
time; training and inference show progress bars.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch

MODELS = ("bevfusion_small", "dgfusion_small")
LABELS = {"bevfusion_small": "BEVFusion", "dgfusion_small": "DGFusion"}
STAGE1 = "transfusion_l_small"
STAGES = 7
# DGFusion's thresholds for the second instance-pair picture (the first uses the config's).
PAIRS_PICTURE_THRESHOLDS = {"gamma": 0.0, "eta": 0.3}


@dataclass
class DemoSettings:
    """What the demo does; the defaults fit the 10-minute budget on 2 CPU cores."""

    scenes: int = 6
    samples_per_scene: int = 4
    stage1_steps: int = 300  # TransFusion-L, shared by both models
    steps: int = 200  # stage 2, per model
    chunk_steps: int = 25
    time_budget: float = 540.0  # seconds for the whole demo
    reserve: float = 100.0  # seconds kept for evaluation, profile, pictures and report
    batch_size: int = 1
    lr: float = 2.0e-3
    warmup_steps: int = 5
    # DGFusion's proposal score and EIP IoU thresholds (the paper: 0.7), and the camera depth hints of
    # stage 2 (both models): the CPU-scale settings that benchmarks/quality.py chose on its development set
    gamma: float = 0.1
    eta: float = 0.1
    depth_hints: bool = True
    profile_repeats: int = 11  # medians of 11: a few seconds, steadier on a busy machine
    profile_warmup: int = 2
    seed: int = 0
    device: str = "cpu"
    progress: bool = True

    @classmethod
    def quick(cls) -> "DemoSettings":
        """The smallest run that still goes through every stage (for tests)."""
        return cls(scenes=2, samples_per_scene=2, stage1_steps=2, steps=2, chunk_steps=1, warmup_steps=1,
                   profile_repeats=1, profile_warmup=0)


class _Progress:
    """``[k/6] stage ... (elapsed)`` lines on stdout."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.stage = 0
        self.timings: dict[str, float] = {}
        self._last = self.start

    def begin(self, text: str) -> None:
        self.stage += 1
        self._text = text
        print(f"[{self.stage}/{STAGES}] {text} (at {self.elapsed():.0f} s)", flush=True)
        self._last = time.perf_counter()

    def end(self) -> None:
        self.timings[self._text] = time.perf_counter() - self._last

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


def run_demo(out: str | Path, settings: DemoSettings | None = None) -> Path:
    """Runs the whole demo into ``out``; returns the path of ``report.md``."""
    from dgfusion.config.presets import get_config
    from dgfusion.data.infos import create_infos
    from dgfusion.data.nuscenes_splits import find_version
    from dgfusion.data.synthetic import make_dataset

    s = settings or DemoSettings()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    progress = _Progress()
    torch.manual_seed(s.seed)
    configs = {name: _demo_config(get_config(name), s) for name in MODELS}
    image_size = configs[MODELS[0]].data.image_size

    progress.begin(f"synthetic dataset: {s.scenes} scenes x {s.samples_per_scene} samples")
    data_root = out / "data"
    if data_root.exists():
        shutil.rmtree(data_root)
    make_dataset(data_root, scenes=s.scenes, samples_per_scene=s.samples_per_scene, seed=s.seed,
                 image_size=_camera_size(image_size), progress=s.progress)
    version = find_version(data_root)
    infos = {split: create_infos(data_root, version, split, out_path=data_root / f"dgfusion_infos_{split}.pkl")
             for split in ("train", "val")}
    progress.end()

    progress.begin(f"stage 1: {STAGE1} (LiDAR only, GT-sampling), {s.stage1_steps} steps")
    stage1 = _train_stage1(data_root, out / "work" / STAGE1, s)
    progress.end()

    progress.begin(f"stage 2, both from stage 1: up to {s.steps} steps each, batch {s.batch_size}, "
                   f"alternating chunks of {s.chunk_steps}")
    trained = _train_both(configs, data_root, out / "work", s, progress, init_from=stage1["checkpoint"])
    trained[STAGE1] = stage1
    progress.end()

    progress.begin(f"evaluate both on val ({len(infos['val'])} samples): devkit, breakdown, recall")
    evals = {name: _evaluate(configs[name], trained[name], data_root, out / "eval" / name, s) for name in MODELS}
    progress.end()

    progress.begin("profile both (trained weights, same sample)")
    profile = _profile(configs, trained, data_root, s)
    from dgfusion.tools.profile import write_profile

    write_profile(profile, out / "profile")
    progress.end()

    progress.begin("pictures")
    pictures = _pictures(configs, trained, data_root, out / "pictures", s, profile)
    progress.end()

    progress.begin("report")
    report = _write_report(out, s, infos, trained, evals, profile, pictures, progress)
    progress.end()
    print(f"demo finished in {progress.elapsed():.0f} s; report: {report}", flush=True)
    return report


def _demo_config(cfg, s: DemoSettings, steps: int | None = None):
    """The named config with the demo's short schedule (a higher lr and a short warm-up for few
    steps), the camera depth hints of stage 2 and, for DGFusion, the demo's gamma and eta."""
    from dgfusion.config.schema import merge

    over = {"train": {
        "max_steps": steps or s.steps, "batch_size": s.batch_size, "lr": s.lr, "warmup_steps": s.warmup_steps,
        "seed": s.seed, "log_interval": 1,
    }, "data": {"num_workers": 0}}
    if cfg.camera is not None and s.depth_hints:
        over["camera"] = {"use_depth_hints": True}
    if cfg.dgfusion is not None:
        over["dgfusion"] = {"gamma": s.gamma, "eta": s.eta}
    return merge(cfg, over)


def _train_stage1(data_root: Path, work: Path, s: DemoSettings) -> dict:
    """Stage 1: ``transfusion_l_small`` from random weights, with GT-sampling from the training split."""
    from dgfusion.config.presets import get_config
    from dgfusion.data.gt_sampling import create_gt_database
    from dgfusion.engine.train import train

    cfg = _demo_config(get_config(STAGE1), s, steps=s.stage1_steps)
    if cfg.data.gt_sampling.enabled:
        create_gt_database(data_root, split="train", num_sweeps=cfg.data.num_sweeps, progress=False)
    if work.exists():
        shutil.rmtree(work)
    start = time.perf_counter()
    result = train(cfg, data_root, work, epochs=10_000, progress=s.progress, device=s.device)
    losses = list(result.losses)
    return {"work_dir": work, "steps": result.step, "checkpoint": result.checkpoint, "seconds": time.perf_counter() - start,
            "losses": losses, "first_loss": losses[0] if losses else float("nan"),
            "last_loss": losses[-1] if losses else float("nan"), "stopped_early": False}


def _camera_size(model_size) -> tuple[int, int]:
    """The synthetic cameras' size: the model's input height scaled by 1.5 (resized, then cropped)."""
    h, w = model_size
    return (int(round(h * 1.5)), int(w))


def _prune_checkpoints(work_dir: Path, keep: Path) -> None:
    """Deletes the checkpoints that ``keep`` (the one ``latest.pth`` points to) supersedes:
    the chunks would otherwise leave one file per chunk and epoch."""
    for path in work_dir.glob("*.pth"):
        if path.name != "latest.pth" and path.resolve() != keep.resolve():
            path.unlink()


def _train_both(configs: dict, data_root: Path, work: Path, s: DemoSettings, progress: _Progress,
                init_from: Path | None = None) -> dict:
    """Trains the models in alternating chunks until ``s.steps`` or the time budget; same steps for both.
    The first chunk starts from ``init_from``'s weights (stage 1), later ones resume."""
    from dgfusion.engine.train import train

    trained = {name: {"work_dir": work / name, "steps": 0, "seconds": 0.0, "losses": []} for name in configs}
    for t in trained.values():
        if t["work_dir"].exists():
            shutil.rmtree(t["work_dir"])
    done = 0
    while done < s.steps:
        target = min(done + s.chunk_steps, s.steps)
        round_start = time.perf_counter()
        for name, cfg in configs.items():
            t = trained[name]
            start = time.perf_counter()
            # epochs only bounds the run: train.max_steps (the demo's steps) ends it and sets the schedule.
            result = train(cfg, data_root, t["work_dir"], resume=done > 0, epochs=10_000, stop_at_step=target,
                           progress=s.progress, device=s.device, init_from=init_from if done == 0 else None)
            t.update(steps=result.step, checkpoint=result.checkpoint)
            _prune_checkpoints(t["work_dir"], Path(result.checkpoint))
            t["seconds"] += time.perf_counter() - start
            t["losses"] += list(result.losses)
        done = target
        round_s = time.perf_counter() - round_start
        print(f"    both models at step {done}/{s.steps} (round {round_s:.0f} s, at {progress.elapsed():.0f} s)", flush=True)
        if done < s.steps and progress.elapsed() + round_s * 1.1 + s.reserve > s.time_budget:
            print(f"    time budget: stopping both models at step {done} (next round would end past "
                  f"{s.time_budget - s.reserve:.0f} s)", flush=True)
            break
    for t in trained.values():
        t["first_loss"] = t["losses"][0] if t["losses"] else float("nan")
        t["last_loss"] = t["losses"][-1] if t["losses"] else float("nan")
        t["stopped_early"] = t["steps"] < s.steps
    return trained


def _evaluate(cfg, trained: dict, data_root: Path, out: Path, s: DemoSettings) -> dict:
    """``dgfusion evaluate --breakdown`` of the trained checkpoint on the val split."""
    from dgfusion.engine.evaluate import evaluate

    summary = evaluate(cfg, trained["checkpoint"], data_root, out_dir=out, eval_set="val", device=s.device,
                       progress=s.progress, breakdown=True)
    metrics = json.loads((out / "metrics.json").read_text())
    return {"summary": summary, "breakdown": json.loads((out / "breakdown.json").read_text()), "dir": out,
            "activity": metrics.get("instance_activity")}


def _activity_text(activity: dict | None) -> str:
    """How often EIP / C-HIP / L-HIP were non-empty over the val samples, and their mean sizes."""
    if not activity:
        return "No instance-module activity was recorded."
    rows = ["| pairs | non-empty in | mean per sample |", "|---|---|---|"]
    rows += [f"| {kind.upper().replace('_', '-')} | {100 * activity[f'{kind}_nonempty']:.0f}% | {activity[f'{kind}_mean']:.2f} |"
             for kind in ("eip", "c_hip", "l_hip")]
    return (f"Over {activity['samples']} val samples: {activity['lidar_instances']:.1f} LiDAR and "
            f"{activity['camera_instances']:.1f} camera instances per sample passed gamma.\n\n" + "\n".join(rows)
            + "\n\nPGIE enhances the camera map at EIP and C-HIP pairs, IGPE the LiDAR map at L-HIP pairs: "
            "with no pair they do nothing, and DGFusion differs from BEVFusion only by its proposal heads' losses.")


def _profile(configs: dict, trained: dict, data_root: Path, s: DemoSettings) -> dict:
    from dgfusion.engine.data import build_dataset
    from dgfusion.engine.evaluate import load_detector
    from dgfusion.tools.profile import profile_pair

    dg_cfg = configs["dgfusion_small"]
    models = {
        "dgfusion": load_detector(dg_cfg, trained["dgfusion_small"]["checkpoint"]),
        "baseline": load_detector(configs["bevfusion_small"], trained["bevfusion_small"]["checkpoint"]),
    }
    dataset = build_dataset(dg_cfg, data_root, None, split="val", training=False)
    return profile_pair(dg_cfg, dataset, models=models, device=s.device, repeats=s.profile_repeats, warmup=s.profile_warmup,
                        data_repeats=max(1, s.profile_repeats))


def _pictures(configs: dict, trained: dict, data_root: Path, out: Path, s: DemoSettings, profile: dict) -> dict[str, Path]:
    from dgfusion.tools.visualize import draw_curves, visualize_sample

    pictures = {"curves": draw_curves(out / "curves.png", {LABELS[n]: trained[n]["work_dir"] for n in MODELS},
                                      title=f"training, {trained[MODELS[0]]['steps']} steps")}
    for name in MODELS:
        for path in visualize_sample(configs[name], trained[name]["checkpoint"], data_root, out,
                                     split="val", index=0, score_threshold=0.1, device=s.device, prefix=f"{name}_"):
            pictures[path.stem] = path
    counts = profile["models"]["dgfusion"].get("counts", {})
    if not counts.get("LiDAR instances") or not counts.get("camera instances"):
        # After a short training no proposal reaches gamma 0.7 and few proposal boxes overlap
        # at eta 0.7: show the matching of the same weights with relaxed thresholds.
        relaxed = ", ".join(f"{k} {v:g}" for k, v in PAIRS_PICTURE_THRESHOLDS.items())
        for path in visualize_sample(configs["dgfusion_small"], trained["dgfusion_small"]["checkpoint"], data_root, out,
                                     split="val", index=0, device=s.device, prefix="dgfusion_small_relaxed_",
                                     kinds=("pairs",), **PAIRS_PICTURE_THRESHOLDS):
            pictures[f"dgfusion_small_pairs ({relaxed} for the picture only)"] = path
    return pictures


def _write_report(out: Path, s: DemoSettings, infos: dict, trained: dict, evals: dict, profile: dict,
                  pictures: dict[str, Path], progress: _Progress) -> Path:
    from dgfusion.evaluation import report as rep
    from dgfusion.evaluation.breakdown import to_markdown as breakdown_md
    from dgfusion.tools.profile import to_markdown as profile_md

    a, b = MODELS
    la, lb = LABELS[a], LABELS[b]
    summaries = {LABELS[n]: evals[n]["summary"] for n in MODELS}
    train_rows = ["| Model | steps | first loss | last loss | time [s] |", "|---|---|---|---|---|"]
    for n in (STAGE1, *MODELS):
        t = trained[n]
        label = LABELS.get(n, "TransFusion-L (stage 1)")
        train_rows.append(f"| {label} | {t['steps']} | {t['first_loss']:.3f} | {t['last_loss']:.3f} | {t['seconds']:.0f} |")
    timing = "\n".join(f"- {stage}: {sec:.0f} s" for stage, sec in progress.timings.items())
    stopped = (f" of the planned {s.steps}: stopped by the {s.time_budget:.0f} s time budget"
               if trained[a]["stopped_early"] else "")
    sections = [
        ("Set-up", (
            f"Synthetic nuScenes-format data: {s.scenes} scenes x {s.samples_per_scene} keyframes "
            f"({len(infos['train'])} train, {len(infos['val'])} val samples) with LiDAR-hard and camera-hard "
            f"instances, in `data/`. Stage 1: `{STAGE1}` (LiDAR only, GT-sampling) trained "
            f"{trained[STAGE1]['steps']} steps; both models then started from its LiDAR encoder, BEV backbone and "
            f"head (`--init-from`) and trained {trained[a]['steps']} steps{stopped} (batch {s.batch_size}, "
            f"lr {s.lr:g}, warm-up {s.warmup_steps} steps, over {s.steps} steps) from the "
            f"same seed on the same samples{' with camera depth hints' if s.depth_hints else ''}; DGFusion with gamma "
            f"{s.gamma:g} and eta {s.eta:g} (the paper: 0.7). "
            "After so few steps the numbers show the pipeline working, not the "
            "paper's accuracy.\n\n" + "\n".join(train_rows)
        )),
        ("Training curves", rep.image(pictures["curves"], out, "training curves")),
        (f"{lb}'s instance modules on val", _activity_text(evals[b].get("activity"))),
        ("nuScenes metrics (devkit, val)", rep.metrics_table(summaries) + "\n\n" + rep.per_class_table(summaries)),
        (f"{lb} vs {la}: hard-instance breakdown (+ = {lb} - {la})",
         rep.breakdown_comparison(evals[a]["breakdown"], evals[b]["breakdown"], la, lb)
         + "\n\n" + evals[a]["breakdown"]["masking_note"]),
        (f"{lb} vs {la}: recall at 3D IoU (class-agnostic, OpenPCDet's rule)",
         rep.recall_comparison(evals[a]["breakdown"], evals[b]["breakdown"], la, lb)),
        (f"Hard-instance breakdown: {la}", breakdown_md(evals[a]["breakdown"])),
        (f"Hard-instance breakdown: {lb}", breakdown_md(evals[b]["breakdown"])),
        ("Latency per component", profile_md(profile)),
        ("Pictures (val sample 0, predictions with score >= 0.1)", "\n\n".join(
            rep.image(path, out, key) for key, path in pictures.items() if key != "curves")),
        ("Files", (
            "- `eval/<model>/`: results JSON, devkit metrics, `breakdown.json` / `breakdown.md`\n"
            "- `profile/profile.json`, `profile/profile.md`\n- `work/<model>/`: checkpoints, `log.jsonl`, TensorBoard\n"
            f"- compare the runs again: `dgfusion compare {out}/eval/{a} {out}/eval/{b}`\n\nStage times:\n\n{timing}"
        )),
    ]
    text = rep.render("dgfusion demo report", sections)
    path = out / "report.md"
    path.write_text(text)
    (out / "report.json").write_text(json.dumps({
        "settings": s.__dict__,
        "training": {n: {k: (str(v) if isinstance(v, Path) else v) for k, v in t.items() if k != "losses"}
                     for n, t in trained.items()},
        "metrics": {LABELS[n]: evals[n]["summary"] for n in MODELS},
        "instance_activity": evals[b].get("activity"),
        "profile_ratio": profile["ratio"],
        "stage_seconds": progress.timings,
    }, indent=2, default=str))
    return path
