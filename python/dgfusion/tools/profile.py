"""``dgfusion profile CONFIG``: per-component forward latency of DGFusion and its baseline.

The components are the paper's latency table: multi-modal encoders
(``extract_lidar`` + ``extract_camera``), the Instance Match Modules IFG and
DIPM, the Dual-guided Modules (PGIE + IGPE) and the prediction (fuser, BEV
backbone, head forward and decoding). Both detectors are built from ``CONFIG``
(the baseline is the same config with ``dgfusion = None``: same encoders,
fuser, backbone and head), run the same batch in the same process, and the
table reports the overhead ratio DGFusion / baseline of the whole forward.

Timing: ``--warmup`` untimed forwards, then ``--repeats`` timed ones, the two
models taking turns forward by forward (so a drift of the machine's speed hits
both alike); each number is the median over the repeats of that component's
time in one forward (per-sample calls such as DIPM are summed within the
forward). Stages are
timed by wrapping the model's stage methods and hooking its submodules for the
run only; on CUDA every boundary calls ``torch.cuda.synchronize``. Voxelisation
(done in the data workers, not in the model) and data loading (``Dataset[i]``,
which includes it) are timed separately, per sample.

A LiDAR-only config (``transfusion_l_*``, no camera) is profiled alone: LiDAR encoder,
BEV backbone and head (:func:`profile_single`).

With random weights few proposals pass ``gamma``, so the instance modules have
little to do; the table gives the instance and pair counts. ``--gamma 0``
times them at full load; a trained ``--checkpoint`` gives the real load.
"""

from __future__ import annotations

import contextlib
import copy
import json
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import torch
from torch import nn

from dgfusion import ops

# (row label, stages it sums): the paper's rows, then the detail rows.
TABLE_ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Multi-modal encoders", ("lidar_encoder", "camera_encoder")),
    ("- LiDAR encoder", ("lidar_encoder",)),
    ("- camera encoder", ("camera_encoder",)),
    ("Instance Match Modules - IFG", ("ifg",)),
    ("- GCNet context F_C'", ("ifg_context",)),
    ("- proposal heads (LiDAR + camera)", ("ifg_heads",)),
    ("- proposal decoding", ("ifg_decode",)),
    ("- key samples", ("ifg_rest",)),
    ("Instance Match Modules - DIPM", ("dipm",)),
    ("Dual-guided Modules (PGIE + IGPE)", ("pgie", "igpe")),
    ("- enhance, rest (losses off in eval)", ("enhance_rest",)),
    ("Prediction (fuser + BEV backbone + head)", ("fuser", "bev_backbone", "head", "decode")),
    ("- fuser", ("fuser",)),
    ("- BEV backbone", ("bev_backbone",)),
    ("- head + decoding", ("head", "decode")),
)
INSTANCE_STAGES = ("ifg", "dipm", "pgie", "igpe")
IFG_DETAIL = ("ifg_context", "ifg_heads", "ifg_decode")
# Stages that partition the forward (the others are parts of these).
TOP_STAGES = ("lidar_encoder", "camera_encoder", *INSTANCE_STAGES, "enhance_rest", "fuser", "bev_backbone", "head", "decode")


class StageTimer:
    """Accumulates wall time per stage label within one forward; ``sync`` runs at each boundary."""

    def __init__(self, sync: Callable[[], None]):
        self.sync = sync
        self.current: dict[str, float] = defaultdict(float)
        self._undo: list[Callable[[], None]] = []
        self._starts: dict[str, float] = {}

    @contextlib.contextmanager
    def time(self, label: str) -> Iterator[None]:
        self.sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self.sync()
            self.current[label] += time.perf_counter() - start

    def wrap(self, owner, name: str, label: str) -> None:
        """Times calls of ``owner.name`` (a method or a plain callable attribute) until :meth:`restore`."""
        had_own = name in vars(owner)
        original = getattr(owner, name)
        own_value = vars(owner).get(name)

        def timed(*args, **kwargs):
            with self.time(label):
                return original(*args, **kwargs)

        setattr(owner, name, timed)
        self._undo.append(lambda: setattr(owner, name, own_value) if had_own else delattr(owner, name))

    def hook(self, module: nn.Module, label: str) -> None:
        """Times ``module``'s forward with hooks until :meth:`restore`."""

        def pre(_module, _inputs):
            self.sync()
            self._starts[label] = time.perf_counter()

        def post(_module, _inputs, _output):
            self.sync()
            self.current[label] += time.perf_counter() - self._starts.pop(label)

        handles = [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
        self._undo.append(lambda: [h.remove() for h in handles])

    def take(self) -> dict[str, float]:
        """The stage times of the forward just run (seconds), and a fresh start."""
        out, self.current = dict(self.current), defaultdict(float)
        return out

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def instrument(model: nn.Module, timer: StageTimer) -> None:
    """Wraps the stages of a TransFusion-L / BEVFusion / DGFusion detector (see :data:`TABLE_ROWS`)."""
    for method, label in (("extract_lidar", "lidar_encoder"), ("extract_camera", "camera_encoder"), ("enhance", "enhance"), ("fuse", "fuser")):
        if callable(getattr(model, method, None)):  # a LiDAR-only detector has no camera, enhance or fuse stage
            timer.wrap(model, method, label)
    timer.hook(model.bev_backbone, "bev_backbone")
    timer.hook(model.head, "head")
    timer.wrap(model.head, "decode", "decode")
    for name in INSTANCE_STAGES:
        part = getattr(model, name, None)
        if isinstance(part, nn.Module):
            timer.hook(part, name)
        elif part is not None:  # DIPM is a plain callable (the Rust matcher)
            timer.wrap(model, name, name)
    ifg = getattr(model, "ifg", None)
    if ifg is not None:
        for child, label in (("context", "ifg_context"), ("lidar_head", "ifg_heads"), ("camera_head", "ifg_heads")):
            if isinstance(getattr(ifg, child, None), nn.Module):
                timer.hook(getattr(ifg, child), label)
        if callable(getattr(ifg, "decode", None)):  # both heads' proposals, decoded together
            timer.wrap(ifg, "decode", "ifg_decode")
        else:  # each head decodes its own proposals
            for child in ("lidar_head", "camera_head"):
                if callable(getattr(getattr(ifg, child, None), "decode", None)):
                    timer.wrap(getattr(ifg, child), "decode", "ifg_decode")


@dataclass
class ModelProfile:
    """Median milliseconds per stage (and of the whole forward) over ``repeats`` forwards."""

    name: str
    stages_ms: dict[str, float]
    total_ms: float
    repeats: int
    counts: dict[str, float] = field(default_factory=dict)
    cpu_total_ms: float = float("nan")  # process CPU time of the forward (all threads): steadier on a busy machine
    timed_total_ms: float = float("nan")  # the whole forward in the runs with the stage timers (the stages' sum is below it)

    def row_ms(self, stages: tuple[str, ...]) -> float | None:
        present = [s for s in stages if s in self.stages_ms]
        return sum(self.stages_ms[s] for s in present) if present else None


def profile_models(models: dict[str, nn.Module], batch, *, repeats: int = 10, warmup: int = 3) -> dict[str, ModelProfile]:
    """Times ``model(batch)`` of each model in eval mode, per stage; ``batch`` is on the models' device.

    The models take turns forward by forward (A B A B ...), so a drift of the
    machine's speed (other jobs) affects all of them alike and the ratios stay fair.
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"profile: repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    timers: dict[str, StageTimer] = {}
    per_run: dict[str, list[dict[str, float]]] = {name: [] for name in models}
    counts: dict[str, list[dict[str, float]]] = {name: [] for name in models}
    try:
        for name, model in models.items():
            model.eval()
            timers[name] = StageTimer(_sync_of(model))
            instrument(model, timers[name])
        with torch.no_grad():
            for i in range(warmup + repeats):
                for name, model in models.items():
                    timer = timers[name]
                    timer.take()
                    with timer.time("total"):
                        model(batch)
                    stages = timer.take()
                    if i >= warmup:
                        per_run[name].append(stages)
                        counts[name].append(_instance_counts(model))
    finally:
        for timer in timers.values():
            timer.restore()
    whole = _time_whole(models, batch, repeats)
    return {name: _summarise(name, per_run[name], counts[name], whole[name]) for name in models}


def _sync_of(model: nn.Module) -> Callable[[], None]:
    """Waits for the model's device: ``torch.cuda.synchronize`` on a GPU, nothing on the CPU."""
    device = next(model.parameters()).device
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


def _time_whole(models: dict[str, nn.Module], batch, repeats: int) -> dict[str, list[tuple[float, float]]]:
    """``(wall, process CPU)`` seconds of each model's whole forward, without the stage timers
    (their hooks and syncs cost more in the model with more stages), models taking turns."""
    out: dict[str, list[tuple[float, float]]] = {name: [] for name in models}
    syncs = {name: _sync_of(model) for name, model in models.items()}
    with torch.no_grad():
        for i in range(1 + repeats):
            for name, model in models.items():
                syncs[name]()
                start, cpu_start = time.perf_counter(), time.process_time()
                model(batch)
                syncs[name]()
                if i >= 1:  # one more warm-up: the models were just uninstrumented
                    out[name].append((time.perf_counter() - start, time.process_time() - cpu_start))
    return out


def profile_model(model: nn.Module, batch, *, repeats: int = 10, warmup: int = 3, name: str = "") -> ModelProfile:
    """:func:`profile_models` of one model."""
    key = name or type(model).__name__
    return profile_models({key: model}, batch, repeats=repeats, warmup=warmup)[key]


def _summarise(
    name: str, per_run: list[dict[str, float]], counts: list[dict[str, float]], whole: list[tuple[float, float]]
) -> ModelProfile:
    """Medians over the runs in ms; ``enhance`` and ``ifg`` minus their timed parts become ``*_rest``.
    The whole forward's wall and CPU times come from the uninstrumented runs ``whole``."""
    labels = sorted({k for run in per_run for k in run})
    medians = {k: 1e3 * statistics.median(run.get(k, 0.0) for run in per_run) for k in labels}
    timed_total = medians.pop("total")
    total = 1e3 * statistics.median(wall for wall, _ in whole)
    cpu_total = 1e3 * statistics.median(cpu for _, cpu in whole)
    if "enhance" in medians:
        inner = sum(medians.get(k, 0.0) for k in INSTANCE_STAGES)
        medians["enhance_rest"] = max(medians.pop("enhance") - inner, 0.0)
    if "ifg" in medians and any(k in medians for k in IFG_DETAIL):
        medians["ifg_rest"] = max(medians["ifg"] - sum(medians.get(k, 0.0) for k in IFG_DETAIL), 0.0)
    mean_counts = {k: statistics.fmean(c[k] for c in counts) for k in counts[0]} if counts and counts[0] else {}
    return ModelProfile(name, medians, total, len(per_run), mean_counts, cpu_total, timed_total)


def time_data(dataset, cfg, *, repeats: int = 5, index: int = 0) -> dict[str, float]:
    """Median milliseconds of ``dataset[index]`` (data loading, voxelisation included) and of the
    voxelisation alone on that sample's points with the config's eval settings."""
    from dgfusion.ops import voxelize

    loading, voxel = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        sample = dataset[index]
        loading.append(time.perf_counter() - start)
        points = sample.points.numpy()
        start = time.perf_counter()
        voxelize(points, cfg.voxel.voxel_size, cfg.voxel.point_cloud_range, cfg.voxel.max_points_per_voxel, cfg.voxel.max_voxels_eval)
        voxel.append(time.perf_counter() - start)
    return {
        "data_loading_ms": 1e3 * statistics.median(loading),
        "voxelisation_ms": 1e3 * statistics.median(voxel),
        "num_points": int(sample.points.shape[0]),
    }


def baseline_config(cfg):
    """The baseline of ``cfg``: the same config with ``dgfusion = None``."""
    base = copy.deepcopy(cfg)
    base.dgfusion = None
    base.name = f"{cfg.name}_baseline" if not cfg.name.startswith("bevfusion") else cfg.name
    return base


def dgfusion_config(cfg):
    """``cfg`` as DGFusion: unchanged when it has ``dgfusion``, else with the default DGFusion settings."""
    from dgfusion.models.dgfusion.config import DGFusionConfig

    out = copy.deepcopy(cfg)
    if out.dgfusion is None:
        out.dgfusion = DGFusionConfig()
        out.name = out.name.replace("bevfusion", "dgfusion")
    return out


def profile_pair(
    cfg,
    dataset,
    *,
    device: str = "cpu",
    checkpoint: str | Path | None = None,
    repeats: int = 10,
    warmup: int = 3,
    index: int = 0,
    data_repeats: int = 5,
    models: dict[str, nn.Module] | None = None,
) -> dict:
    """Profiles DGFusion (``cfg``, or ``cfg`` + default DGFusion settings) and its baseline on
    ``dataset[index]``; returns the JSON-ready result (see :func:`to_markdown`).

    ``checkpoint`` (of either model) loads into the model it was trained as, and its
    shared weights (encoders, fuser, backbone, head) into the other. ``models`` may pass already built (trained)
    ``{"dgfusion": ..., "baseline": ...}`` instead.
    """
    from dgfusion.engine.data import check_index
    from dgfusion.structures import collate

    check_index(index, dataset)
    dg_cfg, base_cfg = dgfusion_config(cfg), baseline_config(cfg)
    models = dict(models or {})
    if not models:
        models = _build_pair(dg_cfg, base_cfg, checkpoint)
    batch = collate([dataset[index]]).to(device)
    models = {key: models[key].to(device) for key in ("baseline", "dgfusion")}
    profiles = profile_models(models, batch, repeats=repeats, warmup=warmup)
    data = time_data(dataset, base_cfg, repeats=data_repeats, index=index)
    ratio = profiles["dgfusion"].total_ms / profiles["baseline"].total_ms
    return {
        "config": dg_cfg.name,
        "baseline_config": base_cfg.name,
        "device": _device_name(device),
        "threads": torch.get_num_threads(),
        "kernel_threads": ops.get_num_threads(),
        "repeats": repeats,
        "warmup": warmup,
        "checkpoint": str(checkpoint) if checkpoint else None,
        "gamma": dg_cfg.dgfusion.gamma,
        "models": {k: _profile_dict(p) for k, p in profiles.items()},
        "ratio": ratio,
        "cpu_ratio": profiles["dgfusion"].cpu_total_ms / profiles["baseline"].cpu_total_ms,
        # Same encoders in both models: this ratio should be close to 1; far from it, the timing was disturbed.
        "encoder_ratio": _encoders(profiles["dgfusion"]) / max(_encoders(profiles["baseline"]), 1e-9),
        "data": data,
    }


def profile_single(
    cfg, dataset, *, device: str = "cpu", checkpoint: str | Path | None = None, repeats: int = 10, warmup: int = 3,
    index: int = 0, data_repeats: int = 5,
) -> dict:
    """Profiles the one detector of ``cfg`` (a LiDAR-only one: there is no baseline to compare) on
    ``dataset[index]``; the JSON-ready result has one entry in ``models``."""
    from dgfusion.engine.data import check_index
    from dgfusion.models import build_detector
    from dgfusion.structures import collate

    check_index(index, dataset)
    model = build_detector(cfg.model)
    if checkpoint:
        from dgfusion.engine.checkpoint import load_model_weights

        load_model_weights(model, checkpoint, cfg.name)
    batch = collate([dataset[index]]).to(device)
    profile = profile_model(model.to(device).eval(), batch, repeats=repeats, warmup=warmup, name=cfg.name)
    return {
        "config": cfg.name, "device": _device_name(device), "threads": torch.get_num_threads(),
        "kernel_threads": ops.get_num_threads(), "repeats": repeats, "warmup": warmup,
        "checkpoint": str(checkpoint) if checkpoint else None, "models": {cfg.name: _profile_dict(profile)},
        "data": time_data(dataset, cfg, repeats=data_repeats, index=index),
    }  # fmt: skip


def to_markdown(result: dict) -> str:
    """The latency table (ms) in the paper's layout, both models side by side, with the ratio
    (a single model's table when ``result`` comes from :func:`profile_single`)."""
    if "baseline" not in result["models"]:
        return _single_markdown(result)
    base, dg = result["models"]["baseline"], result["models"]["dgfusion"]
    lines = [
        f"Latency per forward, batch 1, {result['device']} ({result['threads']} torch threads, "
        f"{result.get('kernel_threads', '?')} Rust kernel threads), "
        f"median of {result['repeats']} after {result['warmup']} warm-up runs; the whole forward "
        "timed in runs of their own, without the per-component timers.",
        "",
        "| Component | BEVFusion (baseline) [ms] | DGFusion [ms] |",
        "|---|---|---|",
        f"| **Model (whole forward)** | **{base['total_ms']:.1f}** | **{dg['total_ms']:.1f}** |",
    ]
    for label, stages in TABLE_ROWS:
        a, b = _row(base, stages), _row(dg, stages)
        if a is None and b is None:
            continue
        lines.append(f"| {label} | {_ms(a)} | {_ms(b)} |")
    lines.append(f"| **DGFusion / baseline** | | **{result['ratio']:.2f}x** |")
    if "cpu_ratio" in result and result["device"] == "CPU":
        lines.append(f"| CPU time of the forward (all threads) | {base['cpu_total_ms']:.1f} | {dg['cpu_total_ms']:.1f} "
                     f"({result['cpu_ratio']:.2f}x) |")
    if "encoder_ratio" in result:
        lines += ["", f"Check: the encoders are the same in both models; their time ratio is {result['encoder_ratio']:.2f} "
                  "(far from 1 means other jobs disturbed the timing: rerun with more --repeats)."]
    data = result["data"]
    lines += [
        "",
        "Outside the model (per sample, reported separately):",
        "",
        "| Step | [ms] |",
        "|---|---|",
        f"| Data loading (`Dataset[i]`, voxelisation included) | {data['data_loading_ms']:.1f} |",
        f"| Voxelisation alone ({data['num_points']} points) | {data['voxelisation_ms']:.2f} |",
    ]
    counts = dg.get("counts") or {}
    if counts:
        lines += ["", "DGFusion load per sample (mean): " + ", ".join(f"{k} {v:.1f}" for k, v in counts.items())
                  + f" (gamma {result['gamma']:g})."]
    return "\n".join(lines) + "\n"


def _single_markdown(result: dict) -> str:
    (name, model), = result["models"].items()
    lines = [
        f"Latency per forward of {name}, batch 1, {result['device']} ({result['threads']} torch threads, "
        f"{result.get('kernel_threads', '?')} Rust kernel threads), median of {result['repeats']} after "
        f"{result['warmup']} warm-up runs.",
        "",
        "| Component | [ms] |",
        "|---|---|",
        f"| **Model (whole forward)** | **{model['total_ms']:.1f}** |",
    ]
    for label, stages in TABLE_ROWS:
        value = _row(model, stages)
        if value is not None:
            lines.append(f"| {label} | {_ms(value)} |")
    data = result["data"]
    lines += ["", f"Data loading (`Dataset[i]`, voxelisation included): {data['data_loading_ms']:.1f} ms; "
              f"voxelisation alone ({data['num_points']} points): {data['voxelisation_ms']:.2f} ms."]
    return "\n".join(lines) + "\n"


def write_profile(result: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Writes ``profile.json`` and ``profile.md`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / "profile.json", out_dir / "profile.md"
    js.write_text(json.dumps(result, indent=2))
    md.write_text(to_markdown(result))
    return js, md


# --------------------------------------------------------------------------- command


def run_profile(
    config: str | Path,
    *,
    device: str = "cpu",
    checkpoint: str | Path | None = None,
    repeats: int = 10,
    warmup: int = 3,
    data_root: str | Path | None = None,
    infos: str | Path | None = None,
    split: str = "val",
    index: int = 0,
    gamma: float | None = None,
    threads: int | None = None,
) -> dict:
    """What ``dgfusion profile`` measures: :func:`profile_pair` of a named config or YAML (its DGFusion
    form, :func:`dgfusion_config`), or :func:`profile_single` of a LiDAR-only one.

    The sample is ``split[index]`` of ``data_root``, or of a tiny synthetic dataset made in a temp
    dir. ``gamma`` overrides the proposal score threshold; ``threads`` sets the CPU threads of
    torch and of the Rust kernels (for the rest of the process). The options are checked before
    any data is made.
    """
    import dataclasses

    from dgfusion.checks import at_least
    from dgfusion.config import load_config
    from dgfusion.engine.distributed import resolve_device

    resolve_device(device)
    at_least("--threads", threads, 1)
    cfg = load_config(config)
    lidar_only = cfg.camera is None
    if lidar_only and gamma is not None:
        raise ValueError(f"profile: --gamma given but config {cfg.name!r} is LiDAR-only (no instance modules)")
    cfg = cfg if lidar_only else dgfusion_config(cfg)
    if gamma is not None:
        cfg.dgfusion = dataclasses.replace(cfg.dgfusion, gamma=float(gamma))  # checked like the config
    if threads is not None:
        torch.set_num_threads(threads)
        ops.set_num_threads(threads)
    with _dataset_for(cfg, data_root, infos, split) as dataset:
        return (profile_single if lidar_only else profile_pair)(
            cfg, dataset, device=device, checkpoint=checkpoint, repeats=repeats, warmup=warmup, index=index,
        )


@contextlib.contextmanager
def _dataset_for(cfg, data_root, infos, split: str):
    """The dataset of ``data_root``, or of a tiny synthetic dataset made in a temp dir."""
    from dgfusion.engine.data import build_dataset

    if data_root:
        yield build_dataset(cfg, data_root, infos, split=split, training=False)
        return
    import tempfile

    from dgfusion.data.synthetic import make_dataset

    with tempfile.TemporaryDirectory(prefix="dgfusion_profile_") as tmp:
        root = Path(tmp) / "data"
        print(f"profile: no --data-root, making a tiny synthetic dataset in {root}")
        make_dataset(root, scenes=2, samples_per_scene=2, seed=0, image_size=_image_size(cfg))
        yield build_dataset(cfg, root, None, split=split, training=False, work_dir=Path(tmp))


def _image_size(cfg) -> tuple[int, int]:
    """Synthetic images a little larger than the model's input, as camera images are."""
    h, w = cfg.data.image_size
    return (2 * h, 2 * w)


def _build_pair(dg_cfg, base_cfg, checkpoint) -> dict[str, nn.Module]:
    """Both detectors; ``checkpoint`` loads fully (checked) into the one it was trained as, and
    its shared weights (encoders, fuser, backbone, head) into the other."""
    from dgfusion.models import build_detector

    models = {"dgfusion": build_detector(dg_cfg.model), "baseline": build_detector(base_cfg.model)}
    if checkpoint:
        from dgfusion.engine.checkpoint import check_compatible, load_checkpoint

        ckpt = load_checkpoint(checkpoint)
        extra = set(models["dgfusion"].state_dict()) - set(models["baseline"].state_dict())
        own = "dgfusion" if extra & set(ckpt["model"]) else "baseline"
        cfgs = {"dgfusion": dg_cfg, "baseline": base_cfg}
        check_compatible(ckpt, models[own], cfgs[own].name, source=f"checkpoint {checkpoint}")
        for key, model in models.items():
            state = model.state_dict()
            shared = {k: v for k, v in ckpt["model"].items() if k in state and state[k].shape == v.shape}
            model.load_state_dict(shared, strict=key == own)
        if own == "baseline":
            print("profile: a baseline checkpoint; DGFusion's instance modules keep random weights", flush=True)
    return {k: m.eval() for k, m in models.items()}


def _instance_counts(model) -> dict[str, float]:
    matches = getattr(model, "last_matches", None)
    if not matches:
        return {}
    n = len(matches)
    return {
        "LiDAR instances": sum(len(m.lidar_centres) for m in matches) / n,
        "camera instances": sum(len(m.camera_centres) for m in matches) / n,
        "EIP": sum(len(m.eip) for m in matches) / n,
        "C-HIP": sum(len(m.c_hip) for m in matches) / n,
        "L-HIP": sum(len(m.l_hip) for m in matches) / n,
    }


def _encoders(p: ModelProfile) -> float:
    return p.stages_ms.get("lidar_encoder", 0.0) + p.stages_ms.get("camera_encoder", 0.0)


def _profile_dict(p: ModelProfile) -> dict:
    return {
        "total_ms": p.total_ms,
        "cpu_total_ms": p.cpu_total_ms,
        "timed_total_ms": p.timed_total_ms,
        "stages_ms": p.stages_ms,
        "rows_ms": {label: p.row_ms(stages) for label, stages in TABLE_ROWS if p.row_ms(stages) is not None},
        "counts": p.counts,
    }


def _row(model: dict, stages: tuple[str, ...]) -> float | None:
    present = [s for s in stages if s in model["stages_ms"]]
    return sum(model["stages_ms"][s] for s in present) if present else None


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}" if value >= 1 else f"{value:.2f}"


def _device_name(device: str) -> str:
    if device == "cuda":
        return torch.cuda.get_device_name()
    return "CPU"
