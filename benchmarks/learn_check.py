"""Does the detector really learn? CPU runs through the real engine and the devkit metric.

1. Overfit: ``bevfusion_small`` trained on ONE synthetic sample (augmentation off) for a
   few hundred steps, then evaluated on that sample alone (the devkit's ``DetectionEval``
   restricted with :func:`dgfusion.evaluation.nuscenes.restrict_to_samples`): mAP should
   approach 1.
2. Short run: ``bevfusion_small`` trained on a small synthetic dataset, evaluated on its
   val split: mAP clearly above 0 and a falling loss.
3. Camera only (``--camera-steps N``, off by default): ``bevfusion_small`` with its LiDAR
   BEV zeroed, trained on the short run's data and evaluated on data of another generator
   seed (unseen scenes). It reports the devkit's AP, the recall at 2 m centre distance and
   how much of the camera BEV map's energy ``||F_C||`` lies on the objects: the mean over
   object cells divided by the mean over the other cells, each cell's energy first divided
   by the mean at its range (LSS pools more frustum points into near cells), trained and at
   initialisation (about 1). It draws ``camera_bev.png`` in ``--out``: that range-normalised
   ``||F_C||`` of one unseen sample with its GT boxes, at initialisation and trained.
   ``--camera-set KEY=VALUE`` (repeatable) overrides a dotted key of that config, the value
   read as YAML (``camera.use_depth_hints=true``, ``data.image_size=[128,352]``);
   ``--camera-source-size H W`` renders its synthetic cameras at another size (default
   96 176, the size ``bevfusion_small``'s 64 x 176 input is cropped from).

``--reuse-data`` keeps synthetic data already in ``--out`` that was made with the same
arguments (the generator is deterministic), so that runs of several variants render it once.

    python benchmarks/learn_check.py --out /tmp/learn_check [--overfit-steps 300] [--short-steps 400] [--camera-steps 400]

The devkit's mAP averages over all 10 classes, so a sample lacking a class cannot reach 1;
the table also gives mAP* over the classes present. Prints a table and writes ``learn_check.json`` (numbers and loss curves) to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from dgfusion.config import DetectorConfig, get_config, merge
from dgfusion.data.infos import create_infos
from dgfusion.data.synthetic import make_dataset
from dgfusion.engine.data import build_dataset
from dgfusion.engine.distributed import DistContext
from dgfusion.engine.evaluate import run_inference
from dgfusion.engine.train import fit
from dgfusion.evaluation.nuscenes import export_results, load_nusc, make_detection_eval, write_results
from dgfusion.models import build_detector
from dgfusion.models.bevfusion import BEVFusion
from dgfusion.conventions import BevGrid
from dgfusion.structures import Batch, collate

NO_AUGMENT = {
    "flip_x": False, "flip_y": False, "rotation_range": [0.0, 0.0], "translation_std": 0.0,
    "scale_range": [1.0, 1.0], "image_resize_range": [0.465, 0.465], "image_rotation_range": [0.0, 0.0],
    "image_flip": False,
}  # fmt: skip


class CameraOnlyBEVFusion(BEVFusion):
    """BEVFusion whose LiDAR BEV ``F_L`` is all zeros: what the camera branch alone can detect."""

    def extract_lidar(self, batch: Batch) -> torch.Tensor:
        grid = self.bev_grid
        return batch.images.new_zeros(batch.batch_size, self.cfg.lidar.out_channels, grid.height, grid.width)


def synthetic(out_dir: Path, reuse: bool, **kwargs) -> Path:
    """``make_dataset(out_dir, **kwargs)``; with ``reuse`` an existing one of the same arguments is kept
    (``splits.json``, written last, records them)."""
    splits = out_dir / "splits.json"
    if reuse and splits.is_file():
        made = json.loads(splits.read_text()).get("generator", {})
        if all(made.get(k) == (list(v) if isinstance(v, tuple) else v) for k, v in kwargs.items()):
            return out_dir
    return make_dataset(out_dir, overwrite=True, **kwargs)


def train(model: torch.nn.Module, cfg: DetectorConfig, data_root: Path, records: list, work: Path) -> dict:
    """Fits ``model`` on ``records``; returns the step count, time and loss curve."""
    ctx = DistContext(0, 1, 0, torch.device("cpu"))
    dataset = build_dataset(cfg, data_root, records, split="train", training=True)
    tic = time.perf_counter()
    result = fit(model, dataset, cfg, work, overwrite=True, ctx=ctx, workers=cfg.data.num_workers, progress=True)
    train_s = time.perf_counter() - tic
    losses = result.losses
    k = max(1, len(losses) // 10)
    return {
        "steps": result.step,
        "train_s": train_s,
        "loss_first": float(np.mean(losses[:k])),
        "loss_last": float(np.mean(losses[-k:])),
        "loss_curve": [float(np.mean(losses[i : i + k])) for i in range(0, len(losses), k)],
    }


def evaluate(model: torch.nn.Module, cfg: DetectorConfig, data_root: Path, records: list, eval_set: str, work: Path):
    """Devkit metrics of ``model`` on ``records``; returns them and the constructed ``DetectionEval``."""
    eval_ds = build_dataset(cfg, data_root, records, split=eval_set, training=False)
    dets, metas = run_inference(model, eval_ds, torch.device("cpu"), progress=False)
    path = write_results(export_results(dets, metas), work / "results_nusc.json")
    evaluator = make_detection_eval(
        load_nusc(data_root), path, eval_set, work / "eval", sample_tokens=[m["token"] for m in metas]
    )
    summary = evaluator.evaluate()[0].serialize()
    # the devkit averages over all 10 classes; a class without GT in these samples scores AP 0
    present = sorted({b.detection_name for b in evaluator.gt_boxes.all})
    metrics = {
        "mAP": summary["mean_ap"],
        "mAP_present": float(np.mean([summary["mean_dist_aps"][c] for c in present])),
        "classes_present": present,
        "NDS": summary["nd_score"],
        "class_AP": summary["mean_dist_aps"],
        "num_eval_samples": len(metas),
    }
    return metrics, evaluator


def train_and_eval(
    cfg: DetectorConfig, data_root: Path, train_records: list, eval_records: list, eval_set: str, work: Path
) -> dict:
    """Fits ``cfg`` on ``train_records``, evaluates on ``eval_records``; returns losses, mAP, NDS, time."""
    torch.manual_seed(cfg.train.seed)
    model = build_detector(cfg.model)
    res = train(model, cfg, data_root, train_records, work)
    res.update(evaluate(model, cfg, data_root, eval_records, eval_set, work)[0])
    return res


def overfit(out: Path, steps: int, reuse: bool = False) -> dict:
    root = synthetic(out / "data_overfit", reuse, scenes=2, samples_per_scene=2, seed=1)
    records = create_infos(root, "v1.0-mini", "train")
    def richness(r):  # most classes, then most boxes, among the evaluable (labelled, with points) GT
        valid = r["valid_flag"] & (r["gt_labels"] >= 0)
        return len(set(r["gt_labels"][valid].tolist())), int(valid.sum())

    sample = max(records, key=richness)
    repeat = 25  # one "epoch" = 25 steps on the same sample, so checkpoints stay few
    cfg = merge(
        get_config("bevfusion_small"),
        {
            "data": {"augment": NO_AUGMENT, "cbgs": False, "num_workers": 0},
            "train": {"epochs": -(-steps // repeat), "max_steps": steps, "batch_size": 1, "lr": 2e-3,
                      "warmup_steps": 20, "log_interval": 25},
        },
    )  # fmt: skip
    res = train_and_eval(cfg, root, [sample] * repeat, [sample], "mini_train", out / "work_overfit")
    res["num_gt"] = int(np.sum(sample["valid_flag"] & (sample["gt_labels"] >= 0)))
    return res


def short_run(out: Path, steps: int, reuse: bool = False) -> dict:
    root = synthetic(out / "data_short", reuse, scenes=4, samples_per_scene=4, seed=2)
    train_records = create_infos(root, "v1.0-mini", "train")
    val_records = create_infos(root, "v1.0-mini", "val")
    return train_and_eval(short_config(steps), root, train_records, val_records, "mini_val", out / "work_short")


def short_config(steps: int) -> DetectorConfig:
    return merge(
        get_config("bevfusion_small"),
        {"data": {"num_workers": 0}, "train": {"epochs": 100, "max_steps": steps, "batch_size": 1, "lr": 1e-3,
                                                "warmup_steps": 30, "log_interval": 10}},
    )  # fmt: skip


SOURCE_SIZE = (96, 176)  # the synthetic cameras' (H, W) of the short run


def camera_only(
    out: Path, steps: int, overrides: dict | None = None, source_size: tuple[int, int] = SOURCE_SIZE, reuse: bool = False
) -> dict:
    """Camera-only model trained like the short run (its config with ``overrides`` merged), evaluated on
    scenes of another generator seed; both data sets rendered at ``source_size`` (H, W)."""
    tag = "" if tuple(source_size) == SOURCE_SIZE else f"_{source_size[0]}x{source_size[1]}"
    train_root = synthetic(out / f"data_short{tag}", reuse, scenes=4, samples_per_scene=4, seed=2, image_size=source_size)
    eval_root = synthetic(out / f"data_camera_eval{tag}", reuse, scenes=3, samples_per_scene=4, seed=3, image_size=source_size)
    eval_records = create_infos(eval_root, "v1.0-mini", "train")  # unseen: every sample of another seed's train split
    cfg = merge(short_config(steps), overrides or {})
    torch.manual_seed(cfg.train.seed)
    model = CameraOnlyBEVFusion(cfg.model)
    eval_ds = build_dataset(cfg, eval_root, eval_records, split="mini_train", training=False)
    energy_init = [camera_energy(model, eval_ds[i]) for i in range(len(eval_ds))]
    res = train(model, cfg, train_root, create_infos(train_root, "v1.0-mini", "train"), out / "work_camera")
    metrics, evaluator = evaluate(model, cfg, eval_root, eval_records, "mini_train", out / "work_camera")
    res.update(metrics)
    res["recall_2m"] = centre_distance_recall(evaluator, 2.0)
    energy = [camera_energy(model, eval_ds[i]) for i in range(len(eval_ds))]
    masks = [object_cells(eval_ds[i], model.bev_grid) for i in range(len(eval_ds))]
    grid = model.bev_grid
    res["fc_object_contrast"] = {"trained": energy_contrast(energy, masks, grid), "init": energy_contrast(energy_init, masks, grid)}
    pick = int(np.argmax([m.sum() for m in masks]))
    detections = run_inference(model, torch.utils.data.Subset(eval_ds, [pick]), torch.device("cpu"), progress=False)[0][0]
    res["picture"] = str(draw_camera_bev(out / "camera_bev.png", eval_ds[pick], model.bev_grid,
                                         {"initialisation": energy_init[pick], f"trained {res['steps']} steps": energy[pick]},
                                         detections))  # fmt: skip
    return res


@torch.no_grad()
def camera_energy(model: BEVFusion, sample) -> np.ndarray:
    """``||F_C||`` over channels ``(H, W)`` of one sample, the camera BEV map as it enters the fuser."""
    model.eval()
    return model.extract_camera(collate([sample]))[0].norm(dim=0).numpy()


def object_cells(sample, grid: BevGrid) -> np.ndarray:
    """``(H, W)`` bool: cells whose centre lies in a GT footprint, or that hold a GT centre (cones are
    smaller than a cell)."""
    rows, cols = np.meshgrid(np.arange(grid.height) + 0.5, np.arange(grid.width) + 0.5, indexing="ij")
    centres = np.stack((cols * grid.cell + grid.x_min, rows * grid.cell + grid.y_min), axis=-1)  # (H, W, 2) x, y
    mask = np.zeros((grid.height, grid.width), dtype=bool)
    boxes = sample.gt_boxes.numpy().astype(np.float64)
    for box in boxes:
        d = centres - box[:2]
        c, s = np.cos(box[6]), np.sin(box[6])
        along, across = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
        mask |= (np.abs(along) <= box[3] / 2) & (np.abs(across) <= box[4] / 2)
    rc = np.floor(grid.to_cell(boxes[:, :2])).astype(int)
    inside = (rc >= 0).all(1) & (rc[:, 0] < grid.height) & (rc[:, 1] < grid.width)
    mask[rc[inside, 0], rc[inside, 1]] = True
    return mask


def cell_ranges(grid: BevGrid) -> np.ndarray:
    """``(H, W)`` distance [m] of each cell centre from the LiDAR."""
    rows, cols = np.meshgrid(np.arange(grid.height) + 0.5, np.arange(grid.width) + 0.5, indexing="ij")
    return np.hypot(cols * grid.cell + grid.x_min, rows * grid.cell + grid.y_min)


def range_normalised(energy: np.ndarray, grid: BevGrid, band: float = 1.0) -> np.ndarray:
    """``energy (H, W)`` divided by its mean over the cells of the same ``band``-metre range ring: LSS
    pools more frustum points into near cells, and this takes that falloff out."""
    ring = (cell_ranges(grid) / band).astype(np.int64).ravel()
    mean = np.bincount(ring, energy.ravel()) / np.maximum(np.bincount(ring), 1)
    return energy / np.maximum(mean[ring].reshape(energy.shape), 1e-12)


def energy_contrast(energies: list[np.ndarray], masks: list[np.ndarray], grid: BevGrid, radius: float = 50.0) -> float:
    """Mean range-normalised ``||F_C||`` over object cells / over the other cells, within ``radius`` m
    (the map's corners lie beyond the cameras' depth range), pooled over samples (1: no preference)."""
    near = cell_ranges(grid) <= radius
    normalised = [range_normalised(e, grid) for e in energies]
    on = np.concatenate([e[m & near] for e, m in zip(normalised, masks)])
    off = np.concatenate([e[~m & near] for e, m in zip(normalised, masks)])
    return float(on.mean() / max(off.mean(), 1e-12))


def centre_distance_recall(evaluator, dist: float, score_thresholds=(0.0, 0.1, 0.3)) -> dict:
    """Recall of the devkit's filtered GT at ``dist`` m BEV centre distance, per class and pooled, for
    detections above each score threshold (the devkit's greedy matching: by descending score, each
    detection takes the nearest unmatched GT of its class and sample)."""
    gt_by_key: dict[tuple[str, str], list] = {}
    for box in evaluator.gt_boxes.all:
        gt_by_key.setdefault((box.sample_token, box.detection_name), []).append(np.array(box.translation[:2]))
    matched: dict[tuple[str, str], set] = {key: set() for key in gt_by_key}
    tp_scores: dict[str, list[float]] = {}
    for box in sorted(evaluator.pred_boxes.all, key=lambda b: -b.detection_score):
        key = (box.sample_token, box.detection_name)
        free = [i for i in range(len(gt_by_key.get(key, []))) if i not in matched[key]]
        if not free:
            continue
        d = [np.linalg.norm(gt_by_key[key][i] - np.array(box.translation[:2])) for i in free]
        if min(d) < dist:
            matched[key].add(free[int(np.argmin(d))])
            tp_scores.setdefault(box.detection_name, []).append(box.detection_score)
    num_gt: dict[str, int] = {}
    for (_, name), boxes in gt_by_key.items():
        num_gt[name] = num_gt.get(name, 0) + len(boxes)
    out = {}
    for t in score_thresholds:
        per_class = {c: sum(s >= t for s in tp_scores.get(c, [])) / n for c, n in sorted(num_gt.items())}
        total = sum(sum(s >= t for s in tp_scores.get(c, [])) for c in num_gt) / max(sum(num_gt.values()), 1)
        out[f"score>={t:g}"] = {"all": total, **per_class}
    out["num_gt"] = num_gt
    return out


def draw_camera_bev(path: Path, sample, grid: BevGrid, energies: dict[str, np.ndarray], detections) -> Path:
    """Side by side range-normalised ``||F_C||`` maps (one per entry of ``energies``) of ``sample`` with its GT boxes
    (white dashed) and, on the last, the camera-only detections scoring >= 0.3 (coloured by class)."""
    from dgfusion.tools.visualize import _plt, box_corners_bev, class_colour

    plt = _plt()
    fig, axes = plt.subplots(1, len(energies), figsize=(6.5 * len(energies), 6))
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    for n, (ax, (name, energy)) in enumerate(zip(np.atleast_1d(axes), energies.items())):
        shown = range_normalised(energy, grid)
        im = ax.imshow(shown, origin="lower", extent=extent, cmap="magma", vmax=np.percentile(shown, 99.5))
        fig.colorbar(im, ax=ax, fraction=0.046, label="||F_C|| / mean at its range")
        for corners in box_corners_bev(sample.gt_boxes.numpy()):
            ax.add_patch(plt.Polygon(corners, fill=False, ls="--", lw=0.9, ec="white"))
        if n == len(energies) - 1:
            keep = detections.scores >= 0.3
            for corners, label in zip(box_corners_bev(detections.boxes[keep].numpy()), detections.labels[keep].tolist()):
                ax.add_patch(plt.Polygon(corners, fill=False, lw=1.2, ec=class_colour(label)))
        ax.plot(0, 0, marker="^", color="cyan", ms=5)
        ax.set_xlim(-40, 40)
        ax.set_ylim(-40, 40)
        ax.set_title(f"camera BEV ||F_C|| (range-normalised), {name}")
        ax.set_xlabel("x [m] (LiDAR)")
        ax.set_ylabel("y [m]")
    fig.suptitle("unseen sample (another generator seed): GT dashed, camera-only detections >= 0.3 solid")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def dotted_overrides(items: list[str]) -> dict:
    """``["a.b=1", "a.c=[2, 3]"]`` -> ``{"a": {"b": 1, "c": [2, 3]}}`` (values read as YAML)."""
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--camera-set: expected KEY=VALUE, got {item!r}")
        *parents, leaf = key.split(".")
        node = out
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = yaml.safe_load(value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--overfit-steps", type=int, default=300)
    parser.add_argument("--short-steps", type=int, default=400)
    parser.add_argument("--camera-steps", type=int, default=0, help="train and check the camera-only model (0: skip)")
    parser.add_argument("--camera-set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override of the camera-only config, value as YAML (repeatable)")
    parser.add_argument("--camera-source-size", type=int, nargs=2, default=SOURCE_SIZE, metavar=("H", "W"),
                        help="synthetic camera size of the camera-only data (default: 96 176)")
    parser.add_argument("--reuse-data", action="store_true", help="keep synthetic data in --out made with the same arguments")
    parser.add_argument("--skip", choices=("overfit", "short"), action="append", default=[])
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    args.out.mkdir(parents=True, exist_ok=True)
    report = {}
    if "overfit" not in args.skip:
        report["overfit"] = overfit(args.out, args.overfit_steps, args.reuse_data)
    if "short" not in args.skip:
        report["short"] = short_run(args.out, args.short_steps, args.reuse_data)
    if args.camera_steps > 0:
        report["camera"] = camera_only(
            args.out, args.camera_steps, dotted_overrides(args.camera_set), tuple(args.camera_source_size), args.reuse_data
        )
        report["camera"]["overrides"] = args.camera_set
    (args.out / "learn_check.json").write_text(json.dumps(report, indent=2))
    print(f"\n{'run':<10}{'steps':>7}{'train s':>9}{'loss first':>12}{'loss last':>11}{'ratio':>7}{'mAP':>8}{'mAP*':>8}{'NDS':>8}{'eval n':>8}")
    for name, r in report.items():
        print(
            f"{name:<10}{r['steps']:>7}{r['train_s']:>9.0f}{r['loss_first']:>12.3f}{r['loss_last']:>11.3f}"
            f"{r['loss_last'] / r['loss_first']:>7.2f}{r['mAP']:>8.3f}{r['mAP_present']:>8.3f}{r['NDS']:>8.3f}{r['num_eval_samples']:>8}"
        )
        print("  loss curve: " + " ".join(f"{v:.2f}" for v in r["loss_curve"]))
        print("  class AP: " + ", ".join(f"{k} {v:.2f}" for k, v in r["class_AP"].items()))
    print("mAP* = mean AP over the classes that have ground truth in the evaluated samples")
    if "camera" in report:
        cam = report["camera"]
        print("camera only (F_L zeroed), unseen samples of another generator seed"
              + (f", with {' '.join(cam['overrides'])}:" if cam["overrides"] else ":"))
        for key, rec in cam["recall_2m"].items():
            if key != "num_gt":
                print(f"  recall at 2 m, {key}: " + ", ".join(f"{k} {v:.2f}" for k, v in rec.items()))
        print(f"  GT per class: {cam['recall_2m']['num_gt']}")
        contrast = cam["fc_object_contrast"]
        print(f"  range-normalised ||F_C|| on object cells / elsewhere: trained {contrast['trained']:.2f}, "
              f"at initialisation {contrast['init']:.2f}")
        print(f"  picture: {cam['picture']}")


if __name__ == "__main__":
    main()
