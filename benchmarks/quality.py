"""Does DGFusion detect hard instances better than BEVFusion? The paper's protocol at CPU scale.

    python benchmarks/quality.py [--out quality_out] [--quick] [--seeds 0,1,2] [--ablate pgie,igpe|none]
                                 [--train-data ROOT] [--dev-data ROOT] [--eval-data ROOT] [--on dev|eval]

1. Data: a training set, a development set and an evaluation set from three generator
   seeds (``--train-data`` / ``--dev-data`` / ``--eval-data`` take existing
   nuScenes-format roots instead, real data included).
2. Stage 1: ``transfusion_l_small`` (LiDAR only) on the training set.
3. Stage 2: ``bevfusion_small`` and ``dgfusion_small`` initialised from the same stage-1
   checkpoint (``--init-from``), the same steps, each seed of ``--seeds``; by default
   (``--ablate pgie,igpe``) also DGFusion without PGIE, without IGPE and without both: the last keeps
   the instance proposal heads and their losses but enhances nothing, which separates
   the heads' extra supervision of F_L and F_C' from the dual-guided modules.
4. Evaluation on ``--on`` (``eval`` by default; ``dev`` is where settings are chosen):
   mAP/NDS with the hard-instance breakdown (distance, visibility, size, LiDAR-hard,
   camera-hard, easy), recall at 3D IoU 0.3/0.5/0.7, and the instance-module activity
   (how often EIP / C-HIP / L-HIP are non-empty, and their mean sizes). Its rows
   ``activity: pgie_* / igpe_*`` say how much each module changed its map (``_change``:
   relative Frobenius norm of the change, ``_cells``: fraction of BEV cells touched,
   ``_near_gt_share``: share of the change within 2 m of a GT centre, to compare with
   ``near_gt_cells``, the fraction of cells that are), in % and averaged over the eval samples.
5. ``OUT/report.md`` (mean and spread over seeds for every row, the per-seed numbers,
   the settings and why), ``OUT/quality.json`` and ``OUT/map_by_subset.png``.

Every run is deterministic for a given seed and data (CPU, one process), so two runs of
the same settings give the same numbers. A progress line per stage gives the time left.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shutil
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

# Why the settings are what they are: chosen on the development set (generator seed 200; seed 0 of each
# candidate; `--on dev`), never on the evaluation set. The candidates and their dev-set figures are in
# benchmarks/quality_dev.md.
SETTINGS_NOTE = (
    "Settings chosen on the development set (its own generator seed, seed 0 of each candidate), never on the "
    "evaluation set; the rule (written down after three of the four candidates had run): the highest DGFusion "
    "dev mAP, and among candidates within 0.5 mAP of it the one whose instance modules are most active. Stage "
    "lengths are sized for 60 minutes on 2 quiet CPU cores; "
    "learning rates are the demo's short-schedule ones. Stage 2 of both models uses the camera depth hints of "
    "DepthLSS (as the paper-scale configs do): without them the camera proposals of the small config lie within "
    "5 m of the ego vehicle (the LSS depth is not learnt in 450 steps), so no camera proposal overlaps a LiDAR "
    "one and DIPM forms no pair. gamma = eta = 0.1: at 0.3 (and 0.2) about 0-3 proposals per modality pass and "
    "no pair forms on the dev set; at 0.1 EIP is non-empty in 83% of dev samples. lambda_2 = lambda_3 stay the "
    "paper's 1e-4 (0.01 and 1 gave fewer confident proposals, 1 a loss dominated by the proposal heads)."
)


@dataclass
class StudySettings:
    """What the study runs; the defaults (see ``SETTINGS_NOTE``) are sized for 60 minutes on 2 CPU cores."""

    train_scenes: int = 10
    eval_scenes: int = 10
    samples_per_scene: int = 8
    data_seeds: tuple[int, int, int] = (100, 200, 300)  # train, dev, eval generator seeds
    stage1_steps: int = 900
    stage1_lr: float = 2.0e-3
    stage2_steps: int = 450
    stage2_lr: float = 1.0e-3
    warmup_steps: int = 20
    batch_size: int = 1
    gamma: float = 0.1
    eta: float = 0.1
    proposal_loss_weight: float | None = None  # lambda_2 = lambda_3; None: the config's (the paper's 1e-4)
    depth_hints: bool = True  # stage 2 of both models: LiDAR depth into the camera depth net (DepthLSS)
    seeds: tuple[int, ...] = (0, 1, 2)
    ablate: tuple[str, ...] = ("pgie", "igpe")  # the paper's Table 8 rows: w/o PGIE, w/o IGPE, w/o both
    on: str = "eval"
    eval_split: str | None = None  # None: "train" of a set made here (never trained on), "val" of a given root

    @classmethod
    def quick(cls) -> "StudySettings":
        """A few minutes: tiny data and a few steps (the pipeline, not the effect)."""
        return cls(train_scenes=2, eval_scenes=2, samples_per_scene=2, stage1_steps=4, stage2_steps=3,
                   warmup_steps=1, seeds=(0, 1), ablate=())


@dataclass
class Variant:
    """One stage-2 model: a named config and its overrides."""

    name: str
    base: str
    overrides: dict[str, Any] = field(default_factory=dict)


def variants(s: StudySettings) -> list[Variant]:
    shared = {"camera": {"use_depth_hints": True}} if s.depth_hints else {}
    dg = {"gamma": s.gamma, "eta": s.eta}
    if s.proposal_loss_weight is not None:
        dg["loss_weights"] = [0.99, s.proposal_loss_weight, s.proposal_loss_weight, 1.0e-2]

    def dgfusion(name: str, **off: bool) -> Variant:
        return Variant(name, "dgfusion_small", {**shared, "dgfusion": {**dg, **off}})

    rows = [Variant("BEVFusion", "bevfusion_small", dict(shared)), dgfusion("DGFusion")]
    if "pgie" in s.ablate:
        rows.append(dgfusion("DGFusion w/o PGIE", use_pgie=False))
    if "igpe" in s.ablate:
        rows.append(dgfusion("DGFusion w/o IGPE", use_igpe=False))
    if set(s.ablate) >= {"pgie", "igpe"}:
        rows.append(dgfusion("DGFusion w/o PGIE, IGPE", use_pgie=False, use_igpe=False))
    return rows


class Clock:
    """Progress lines with the time left, from the mean time of the finished units of work."""

    def __init__(self, units: int):
        self.start, self.units, self.done = time.perf_counter(), units, 0

    def line(self, text: str) -> None:
        elapsed = time.perf_counter() - self.start
        left = elapsed / self.done * (self.units - self.done) if self.done else float("nan")
        left_text = "?" if math.isnan(left) else f"{left / 60:.0f} min"
        print(f"[quality {self.done}/{self.units}] {text} (elapsed {elapsed / 60:.1f} min, left ~{left_text})", flush=True)

    def tick(self) -> None:
        self.done += 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    s = StudySettings.quick() if args.quick else StudySettings()
    if args.seeds:
        s.seeds = tuple(int(v) for v in args.seeds.split(","))
    if args.ablate:
        s.ablate = () if args.ablate == "none" else tuple(args.ablate.split(","))
        unknown = set(s.ablate) - {"pgie", "igpe"}
        if unknown:
            raise SystemExit(f"--ablate: unknown module(s) {sorted(unknown)} (choose from pgie, igpe, or none)")
    for name in ("depth_hints", "gamma", "eta", "proposal_loss_weight", "stage1_steps", "stage2_steps"):
        if getattr(args, name) is not None:
            setattr(s, name, getattr(args, name))
    s.on, s.eval_split = args.on, args.eval_split
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    result = run_study(s, out, train_data=args.train_data, dev_data=args.dev_data, eval_data=args.eval_data,
                       work=Path(args.work).resolve() if args.work else None)
    print(f"report: {out / 'report.md'}")
    return 0 if result else 1


def run_study(s: StudySettings, out: Path, *, train_data=None, dev_data=None, eval_data=None,
              work: Path | None = None) -> dict:
    """``work`` (default ``out``) holds the data made here and the training runs; studies that share it
    (a dev-set choice, then the evaluation) reuse every run whose config, data and start are the same."""
    work = work or out
    rows = variants(s)
    clock = Clock(units=3 + 1 + 2 * len(rows) * len(s.seeds))
    roots = {
        "train": _data(work / "data" / "train", train_data, s.train_scenes, s, s.data_seeds[0], clock),
        "dev": _data(work / "data" / "dev", dev_data, s.eval_scenes, s, s.data_seeds[1], clock),
        "eval": _data(work / "data" / "eval", eval_data, s.eval_scenes, s, s.data_seeds[2], clock),
    }
    given = {"dev": dev_data, "eval": eval_data}[s.on]
    split = s.eval_split or ("val" if given else "train")
    _gt_database(roots["train"])
    clock.line(f"stage 1: transfusion_l_small, {s.stage1_steps} steps")
    trained: list[bool] = []  # per training: whether it ran here (False: reused from `work`)
    stage1 = _train(work / "runs", "stage1", "transfusion_l_small", {}, roots["train"], s.stage1_steps, s.stage1_lr,
                    seed=0, s=s, trained=trained)
    clock.tick()
    runs: dict[str, dict[int, dict]] = {v.name: {} for v in rows}
    for seed in s.seeds:
        for v in rows:
            clock.line(f"stage 2: {v.name}, seed {seed}, {s.stage2_steps} steps from stage 1")
            ckpt = _train(work / "runs", f"{_slug(v.name)}_seed{seed}", v.base, v.overrides, roots["train"],
                          s.stage2_steps, s.stage2_lr, seed=seed, s=s, init_from=stage1, trained=trained)
            clock.tick()
            clock.line(f"evaluate {v.name}, seed {seed}, on the {s.on} set")
            runs[v.name][seed] = _evaluate(ckpt.parent.parent, ckpt, roots[s.on], split,
                                           out / "eval" / f"{_slug(v.name)}_seed{seed}")
            clock.tick()
    result = {"settings": dataclasses.asdict(s), "settings_note": SETTINGS_NOTE,
              "data": {k: str(v) for k, v in roots.items()}, "eval_split": split, "stage1_checkpoint": str(stage1),
              "variants": {v.name: {"base": v.base, "overrides": v.overrides} for v in rows},
              "runs": {name: {str(seed): r for seed, r in per.items()} for name, per in runs.items()}}
    result["summary"] = summarise(runs)
    result["run_time"] = {"wall_min": round((time.perf_counter() - clock.start) / 60, 2), "machine": _machine(),
                          "trainings": len(trained), "reused": trained.count(False)}
    (out / "quality.json").write_text(json.dumps(result, indent=2, default=_json_default))
    plot = _plot(result["summary"], out / "map_by_subset.png")
    (out / "report.md").write_text(to_markdown(result, plot))
    clock.line("done")
    return result


# --------------------------------------------------------------------------- stages


def _data(root: Path, given: str | None, scenes: int, s: StudySettings, seed: int, clock: Clock) -> Path:
    if given:
        clock.tick()
        return Path(given).resolve()
    from dgfusion.data.synthetic import make_dataset

    clock.line(f"synthetic data {root.name}: {scenes} scenes x {s.samples_per_scene}, generator seed {seed}")
    if not (root / "splits.json").is_file():
        make_dataset(root, scenes=scenes, samples_per_scene=s.samples_per_scene, seed=seed, overwrite=True)
    clock.tick()
    return root


def _gt_database(data_root: Path) -> None:
    """The GT-sampling database of the training split (stage 1 pastes its objects), made once."""
    if (data_root / "dgfusion_gt_database_train").is_dir():
        return
    from dgfusion.config import load_config
    from dgfusion.data.gt_sampling import create_gt_database

    sweeps = load_config("transfusion_l_small").data.num_sweeps  # the database holds objects of as many sweeps
    create_gt_database(data_root, split="train", num_sweeps=sweeps, progress=False)


def _train(runs: Path, name: str, base: str, overrides: dict, data_root: Path, steps: int, lr: float, *, seed: int,
           s: StudySettings, init_from: Path | None = None, trained: list[bool]) -> Path:
    """Trains one model (``dgfusion train CONFIG --init-from``); returns its last checkpoint.

    The run lives in ``runs/NAME-HASH``, the hash of its config, data and start, so a finished run
    (``done``) is reused only for the same training: an interrupted study continues where it stopped,
    and a study on another evaluation set or with other settings shares what it can."""
    from dgfusion.config import load_config
    from dgfusion.engine.train import train

    cfg = {"base": base, **overrides}
    cfg["train"] = {**cfg.get("train", {}), "max_steps": steps, "lr": lr, "warmup_steps": s.warmup_steps,
                    "seed": seed, "batch_size": s.batch_size, "log_interval": 10}
    cfg["data"] = {**cfg.get("data", {}), "num_workers": 0}
    text = yaml.safe_dump(cfg)
    key = hashlib.sha256(f"{text}\n{data_root}\n{init_from}".encode()).hexdigest()[:10]
    work = runs / f"{name}-{key}"
    reused = (work / "done").is_file()
    trained.append(not reused)
    if reused:
        return (work / "run" / "latest.pth").resolve()
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    (work / "config_in.yaml").write_text(text)
    # epochs only bounds the run: train.max_steps ends it and sets the schedule
    result = train(load_config(work / "config_in.yaml"), data_root, work / "run", split="train", epochs=10_000,
                   device="cpu", progress=False, init_from=init_from)
    (work / "done").write_text(json.dumps({"steps": result.step, "last_loss": result.losses[-1] if result.losses else None}))
    return (work / "run" / "latest.pth").resolve()


def _evaluate(work: Path, checkpoint: Path, data_root: Path, split: str, out: Path) -> dict:
    """Devkit metrics, breakdown and recall of one checkpoint, and its instance-module activity."""
    from dgfusion.config import load_config
    from dgfusion.engine.evaluate import evaluate

    cfg = load_config(work / "config_in.yaml")
    summary = evaluate(cfg, checkpoint, data_root, out_dir=out, eval_set=split, progress=False, breakdown=True)
    breakdown = json.loads((out / "breakdown.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    return {"mAP": summary["mean_ap"], "NDS": summary["nd_score"], "samples": metrics["num_samples"],
            "subsets": {row["name"]: {"mAP": row["mAP"], "mAP_present": row["mAP_present"], "num_gt": row["num_gt"],
                                      "recall": row["recall"]["recall"]} for row in breakdown["subsets"]},
            "activity": _activity(metrics)}


def _activity(metrics: dict) -> dict[str, float] | None:
    """``evaluate``'s instance-module activity (None for BEVFusion): how often EIP / C-HIP / L-HIP
    were non-empty per sample, their mean sizes, and the instances per sample."""
    activity = metrics.get("instance_activity")
    if not activity:
        return None
    return {k: v for k, v in activity.items() if k != "samples"}


# --------------------------------------------------------------------------- report


def _machine() -> str:
    """The CPU and the threads torch used (``benchmarks/machine.py`` reads the model)."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import cpu_model

    return f"{cpu_model()}, {os.cpu_count()} logical CPUs, {torch.get_num_threads()} torch threads"


def summarise(runs: dict[str, dict[int, dict]]) -> dict[str, dict[str, dict[str, float]]]:
    """``{variant: {row: {"mean", "std", "values"}}}`` over seeds; rows: mAP, NDS, each subset, recalls, activity."""
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    for name, per_seed in runs.items():
        table: dict[str, list[float]] = {}
        for r in per_seed.values():
            for row, value in _rows(r).items():
                table.setdefault(row, []).append(value)
        summary[name] = {row: _stats(values) for row, values in table.items()}
    return summary


def _rows(r: dict) -> dict[str, float]:
    rows = {"mAP": r["mAP"], "NDS": r["NDS"]}
    for subset, v in r["subsets"].items():
        if subset != "all":
            rows[f"mAP {subset}"] = v["mAP"]
    for t, value in r["subsets"]["all"]["recall"].items():
        rows[f"recall @ IoU {t}"] = value
    for key, value in (r["activity"] or {}).items():
        rows[f"activity: {key}"] = value
    return rows


def _stats(values: list[float]) -> dict[str, Any]:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    mean = statistics.fmean(finite) if finite else float("nan")
    std = statistics.pstdev(finite) if len(finite) > 1 else 0.0
    return {"mean": mean, "std": std, "spread": (max(finite) - min(finite)) if finite else float("nan"), "values": values}


def to_markdown(result: dict, plot: Path | None) -> str:
    s, summary = result["settings"], result["summary"]
    names = list(summary)
    rows = list(dict.fromkeys(row for v in summary.values() for row in v))
    lines = [
        "# DGFusion vs BEVFusion at CPU scale", "",
        f"Evaluated on the **{s['on']}** set; seeds {', '.join(map(str, s['seeds']))}; stage 1 "
        f"`transfusion_l_small` {s['stage1_steps']} steps (lr {s['stage1_lr']:g}); stage 2 {s['stage2_steps']} "
        f"steps (lr {s['stage2_lr']:g}) from it; gamma {s['gamma']:g}, eta {s['eta']:g}.",
        _data_line(result), "",
        _run_time(result.get("run_time")),
        result["settings_note"], "",
        "Mean ± standard deviation over seeds (mAP and recall in %; activity: per sample, its map-change rows in %).", "",
        "| row | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
    ]
    for row in rows:
        cells = [_cell(summary[n].get(row), row) for n in names]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines += ["", "## Per seed", "", "| variant | seed | mAP | NDS | LiDAR-hard | camera-hard | easy |", "|---|---|---|---|---|---|---|"]
    for name, per_seed in result["runs"].items():
        for seed, r in per_seed.items():
            sub = r["subsets"]
            hard = [_pct(sub.get(f"hardness {k}", {}).get("mAP")) for k in ("lidar_hard", "camera_hard", "easy")]
            lines.append(f"| {name} | {seed} | {_pct(r['mAP'])} | {_pct(r['NDS'])} | " + " | ".join(hard) + " |")
    if plot is not None:
        lines += ["", f"![mAP by subset]({plot.name})"]
    return "\n".join(lines) + "\n"


def _data_line(result: dict) -> str:
    """The data roots (a dict of set name -> root) and which samples were evaluated."""
    data, seeds = result["data"], result["settings"].get("data_seeds")
    roots = ", ".join(f"{k} `{v}`" for k, v in data.items()) if isinstance(data, dict) else str(data)
    made = f" (generator seeds {'/'.join(map(str, seeds))} where the study made it)" if seeds else ""
    return f"Data{made}: {roots}; evaluated on {_evaluated(result)}."


def _evaluated(result: dict) -> str:
    """Which samples the rows are measured on: the split and its size."""
    samples = {r.get("samples") for per in result["runs"].values() for r in per.values()}
    size = f", {samples.pop()} samples" if len(samples) == 1 and None not in samples else ""
    return f"the `{result.get('eval_split', '?')}` split of the {result['settings']['on']} set{size}"


def _run_time(t: dict | None) -> str:
    if not t:
        return ""
    reused = f", {t['reused']} of them reused from the work folder" if t["reused"] else ", none reused"
    return f"Wall time {t['wall_min']:g} min for {t['trainings']} trainings{reused}; {t['machine']}.\n"


def _cell(stats: dict | None, row: str) -> str:
    if stats is None or stats["mean"] is None or not math.isfinite(stats["mean"]):
        return "-"
    if _is_map_change(row):  # fractions well below 1%: two decimals of a percent
        return f"{100 * stats['mean']:.2f}% ± {100 * stats['std']:.2f}%"
    scale = 1.0 if row.startswith("activity") else 100.0
    return f"{scale * stats['mean']:.1f} ± {scale * stats['std']:.1f}" if scale == 100.0 else \
        f"{stats['mean']:.2f} ± {stats['std']:.2f}"


def _is_map_change(row: str) -> bool:
    """An ``activity:`` row of how much PGIE / IGPE changed the maps (a fraction)."""
    from dgfusion.models.dgfusion.activity import ENHANCEMENT_KEYS

    return row.startswith("activity: ") and row.removeprefix("activity: ") in ENHANCEMENT_KEYS


def _pct(value) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.1f}"


def _plot(summary: dict, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in next(iter(summary.values())) if r == "mAP" or r.startswith("mAP ")]
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(max(6, len(rows) * 0.9), 4))
    width = 0.8 / len(summary)
    for i, (name, table) in enumerate(summary.items()):
        means = [100 * table[r]["mean"] if r in table else 0.0 for r in rows]
        errs = [100 * table[r]["std"] if r in table else 0.0 for r in rows]
        ax.bar([j + i * width for j in range(len(rows))], means, width, yerr=errs, capsize=2, label=name)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(rows))])
    ax.set_xticklabels([r.replace("mAP ", "") for r in rows], rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("mAP (%), mean ± std over seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="quality_out", help="output folder (default: quality_out)")
    p.add_argument("--quick", action="store_true", help="tiny data and a few steps (minutes)")
    p.add_argument("--seeds", help="comma-separated stage-2 seeds (default: 0,1,2)")
    p.add_argument("--ablate", help="comma-separated modules to ablate, adding the paper's Table 8 rows (default: "
                   "pgie,igpe: w/o PGIE, w/o IGPE, w/o both), or none")
    p.add_argument("--on", choices=("dev", "eval"), default="eval", help="the set evaluated (choose settings on dev)")
    p.add_argument("--eval-split", help="split of the evaluated set (default: train of a set made here, val of a given root)")
    p.add_argument("--train-data", help="an existing nuScenes-format root for training")
    p.add_argument("--dev-data", help="an existing root for the development set")
    p.add_argument("--eval-data", help="an existing root for the evaluation set")
    p.add_argument("--work", help="folder of the data made here and the training runs, shared by studies (default: --out)")
    p.add_argument("--gamma", type=float, help=f"proposal score threshold (default: {StudySettings.gamma})")
    p.add_argument("--eta", type=float, help=f"EIP BEV-IoU threshold (default: {StudySettings.eta})")
    p.add_argument("--proposal-loss-weight", type=float,
                   help="lambda_2 = lambda_3, the proposal heads' loss weights (default: the config's)")
    p.add_argument("--depth-hints", action=argparse.BooleanOptionalAction, default=None,
                   help="stage 2 of both models with camera.use_depth_hints, LiDAR depth into the camera depth net "
                   "(default: on)")
    p.add_argument("--stage1-steps", type=int, help=f"default: {StudySettings.stage1_steps}")
    p.add_argument("--stage2-steps", type=int, help=f"default: {StudySettings.stage2_steps}")
    return p


if __name__ == "__main__":
    sys.exit(main())
