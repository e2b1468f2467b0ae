"""Training: ``dgfusion train CONFIG --data-root D --work-dir W [--resume | --init-from CKPT]``.

:func:`fit` is the loop for any detector and dataset honouring the contracts of
:mod:`dgfusion.structures` (``model(batch)`` -> dict of weighted losses);
:func:`train` builds both from a config and a data root. The same code runs in one
process and under ``torchrun`` (DDP, a :class:`ResumableSampler` per rank, rank 0
writes checkpoints and logs).

Work-dir layout::

    config.yaml        the resolved config
    log.jsonl          one JSON record per line (see :func:`fit`)
    tensorboard/       TensorBoard scalars (train/loss, train/<loss name>, train/lr, ...)
    epoch_<e>.pth      checkpoint after epoch e (1-based), written atomically
    step_<s>.pth       checkpoint where a run stopped mid-epoch (max_steps / stop_at_step)
    latest.pth         symlink to the newest checkpoint; ``--resume`` starts there

A work dir that already holds a run (a checkpoint or a non-empty log) is refused unless
the run resumes (``--resume``) or replaces it (``--overwrite``: these files of the old
run are deleted first, anything else in the folder stays), so logs never mix two runs.

On resume, what the log (``log.jsonl`` and TensorBoard) holds after the checkpoint's step
is dropped: those steps are trained again, so each step is logged once. The batch size
must stay (the position in an epoch is counted in batches).

``--init-from CKPT`` starts a new run from the weights of another run's checkpoint
(matched by name and shape, :mod:`dgfusion.engine.init`); ``--resume`` continues a run.

Resuming is exact: model (with its buffers), optimiser, scheduler, GradScaler, the
per-rank RNG states, epoch, step and the position inside the epoch's sample order
are restored, so N steps straight and N/2 + resume + N/2 give the same weights
(bit-for-bit on CPU with ``workers=0``; with data-loader workers it is exact at epoch
boundaries, since worker seeds derive from the epoch only).
"""

from __future__ import annotations

import itertools
import json
import math
import random
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from dgfusion.checks import at_least
from dgfusion.config.detector import DetectorConfig
from dgfusion.config.schema import merge, save_config, to_dict
from dgfusion.engine.config import TrainConfig
from dgfusion.engine import checkpoint as ckpt_io
from dgfusion.engine.distributed import (
    DistContext,
    all_gather_objects,
    all_reduce_sum,
    barrier,
    broadcast_buffers,
    cleanup,
    init_distributed,
)
from dgfusion.engine.optim import StepSchedule, build_optimizer, build_scheduler
from dgfusion.structures import Batch, collate


class NonFiniteLossError(FloatingPointError):
    """Training stopped because a loss (or the gradient norm) was NaN or Inf."""

    def __init__(self, step: int, values: dict[str, float], last_checkpoint: Path | None):
        self.step = step
        self.values = values
        self.last_checkpoint = last_checkpoint
        bad = ", ".join(f"{k}={v}" for k, v in values.items() if not math.isfinite(v))
        where = f"last good checkpoint: {last_checkpoint}" if last_checkpoint else "no checkpoint was written"
        super().__init__(f"non-finite loss at step {step} ({bad}); training stopped before the update, {where}")


class ResumableSampler(DistributedSampler):
    """``DistributedSampler`` that can start part-way through an epoch.

    The order of epoch ``e`` depends only on ``(seed, e)``; ``start`` skips the first
    samples of this rank's share, i.e. the batches a resumed run already trained on.
    Works without a process group (``num_replicas=1, rank=0``).
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, seed: int, shuffle: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(super().__iter__(), self.start, None)

    def __len__(self) -> int:
        return self.num_samples - self.start


@dataclass
class TrainResult:
    """What a run did: optimiser steps done, the next epoch, the last checkpoint, per-step mean losses."""

    step: int
    epoch: int
    checkpoint: Path | None
    losses: list[float] = field(default_factory=list)


def fit(
    model: nn.Module,
    dataset: Dataset,
    cfg: DetectorConfig,
    work_dir: str | Path,
    *,
    resume: bool | str | Path = False,
    overwrite: bool = False,
    ctx: DistContext | None = None,
    workers: int = 0,
    stop_at_step: int | None = None,
    progress: bool = True,
    collate_fn: Callable[[list[Any]], Batch] = collate,
    start_records: Sequence[dict[str, Any]] = (),
) -> TrainResult:
    """Trains ``model`` on ``dataset`` with ``cfg.train``; returns what was done.

    ``resume``: ``True`` continues from ``work_dir/latest.pth``; a path continues from
    that checkpoint. ``overwrite``: replace a run already in ``work_dir`` (see the module
    docstring). ``stop_at_step`` ends the run early (with a checkpoint) without
    changing the schedule, e.g. to fit a time slot; ``--resume`` continues it.
    ``cfg.train.max_steps`` instead shortens the run and its schedule. ``start_records``
    go into ``log.jsonl`` when a new run starts (the ``--init-from`` report).

    ``log.jsonl`` records: ``{"kind": "step", "step", "epoch", "lr", "loss",
    "losses": {name: value}, "grad_norm", "samples_per_s", "time"}`` every
    ``log_interval`` steps (means over the steps since the previous record, over all
    ranks; DGFusion's also hold ``"instances"``, the pair activity of
    :class:`~dgfusion.models.dgfusion.activity.InstanceActivity` over those steps),
    ``{"kind": "epoch", "epoch", "step", "loss", "checkpoint"}`` after each epoch and
    the ``start_records`` first. ``epoch`` is 1-based in records.
    """
    ctx = ctx or init_distributed(None)
    work_dir = Path(work_dir)
    _prepare_work_dir(work_dir, resume, overwrite, stop_at_step, ctx)
    _seed_all(cfg.train.seed + ctx.rank)
    model.to(ctx.device)
    run = _Run.start(model, dataset, cfg, ctx, work_dir)
    if resume:
        run.restore(_resume_path(work_dir, resume))
    net = _distributed(model, cfg, ctx)  # what the steps run: DDP around ``model`` under torchrun
    loader = _loader(dataset, run.sampler, cfg.train, ctx.device, workers, collate_fn)
    logger = _Logger(work_dir, enabled=ctx.is_main, resumed_at=run.step if resume else None)
    if ctx.is_main:
        work_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, work_dir / "config.yaml")
    for rec in () if resume else start_records:
        logger.record(rec)
    try:
        result = _train_epochs(run, net, loader, logger, stop_at_step, progress)
    finally:
        logger.close()
    broadcast_buffers(model, ctx)
    return result


# --------------------------------------------------------------------------- the run's state


@dataclass
class _Run:
    """What a run's steps update and its checkpoints hold, and where it stands.

    ``epoch`` (0-based) and ``epoch_step`` (optimiser steps done in it) place the run in its
    schedule, ``step`` counts all optimiser steps; ``model`` is the bare module (not DDP).
    """

    cfg: DetectorConfig
    ctx: DistContext
    work_dir: Path
    model: nn.Module
    params: list[torch.Tensor]
    optimizer: torch.optim.Optimizer
    scheduler: StepSchedule
    scaler: torch.amp.GradScaler
    amp: bool
    sampler: ResumableSampler
    steps_per_epoch: int
    total_steps: int
    epoch: int = 0
    epoch_step: int = 0
    step: int = 0
    last_checkpoint: Path | None = None
    history: list[float] = field(default_factory=list)  # each step's mean loss

    @classmethod
    def start(cls, model: nn.Module, dataset: Dataset, cfg: DetectorConfig, ctx: DistContext, work_dir: Path) -> _Run:
        """A run at step 0: optimiser, this rank's sample order, the schedule over the run's steps, the GradScaler."""
        tc = cfg.train
        optimizer = build_optimizer(model, tc)
        sampler = ResumableSampler(dataset, ctx.world_size, ctx.rank, seed=tc.seed)
        steps_per_epoch = math.ceil(len(sampler) / tc.batch_size)
        if steps_per_epoch == 0:
            raise ValueError("training dataset is empty")
        total_steps = tc.epochs * steps_per_epoch
        if tc.max_steps is not None:
            total_steps = min(total_steps, tc.max_steps)
        amp = tc.amp and ctx.device.type == "cuda"
        return cls(
            cfg=cfg, ctx=ctx, work_dir=work_dir, model=model, params=[p for p in model.parameters() if p.requires_grad],
            optimizer=optimizer, scheduler=build_scheduler(optimizer, tc, total_steps),
            scaler=torch.amp.GradScaler("cuda", enabled=amp and tc.amp_dtype == "float16"), amp=amp,
            sampler=sampler, steps_per_epoch=steps_per_epoch, total_steps=total_steps,
        )  # fmt: skip

    def restore(self, path: Path) -> None:
        """Continues from checkpoint ``path``: weights, optimiser, schedule, scaler, this rank's RNGs, the position."""
        state = ckpt_io.load_checkpoint(path)
        ckpt_io.check_compatible(state, self.model, self.cfg.name, source=f"checkpoint {path}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.epoch_step, self.step = int(state["epoch"]), int(state["epoch_step"]), int(state["step"])
        if self.ctx.rank < len(state["rng"]):
            ckpt_io.restore_rng_state(state["rng"][self.ctx.rank])
        _check_same_batches(state, self.cfg.train, path)
        if int(state.get("world_size", 1)) != self.ctx.world_size and self.ctx.is_main:
            print(
                f"warning: resuming a {state.get('world_size')}-process run with {self.ctx.world_size} processes; "
                "the sample order after resuming differs from the original run",
                file=sys.stderr,
            )
        self.last_checkpoint = path

    def save(self, name: str) -> None:
        """Checkpoint ``work_dir/name`` of the run where it stands, and ``latest.pth`` pointing to it.

        Every rank takes part (RNG states gathered, weights checked); rank 0 writes.
        """
        rng = all_gather_objects(ckpt_io.capture_rng_state(), self.ctx)
        path = self.work_dir / name
        ckpt_io.assert_finite(self.model)  # on every rank (their weights agree), so all stop together
        if self.ctx.is_main:
            state = {
                "format": ckpt_io.FORMAT,
                "config_name": self.cfg.name,
                "config": to_dict(self.cfg),
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict(),
                "rng": rng,
                "epoch": self.epoch,
                "epoch_step": self.epoch_step,
                "step": self.step,
                "total_steps": self.total_steps,
                "world_size": self.ctx.world_size,
            }
            ckpt_io.save_checkpoint(state, path)
            ckpt_io.update_latest(self.work_dir, path)
        barrier(self.ctx)
        self.last_checkpoint = path

    def stopped(self, stop_at_step: int | None) -> bool:
        """Whether the run has done its steps, or those asked for by ``stop_at_step``."""
        return self.step >= self.total_steps or (stop_at_step is not None and self.step >= stop_at_step)

    def result(self) -> TrainResult:
        return TrainResult(self.step, self.epoch, self.last_checkpoint, self.history)


def _distributed(model: nn.Module, cfg: DetectorConfig, ctx: DistContext) -> nn.Module:
    """``model`` in DDP when the run is distributed; unused parameters are looked for by default with DGFusion."""
    if not ctx.distributed:
        return model
    tc, device = cfg.train, ctx.device
    find_unused = tc.find_unused_parameters if tc.find_unused_parameters is not None else cfg.dgfusion is not None
    return DistributedDataParallel(
        model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=find_unused
    )


def _loader(
    dataset: Dataset,
    sampler: ResumableSampler,
    tc: TrainConfig,
    device: torch.device,
    workers: int,
    collate_fn: Callable[[list[Any]], Batch],
) -> DataLoader:
    """The batches of ``sampler``'s order; its ``generator`` (worker seeds) is seeded per epoch by the loop."""
    return DataLoader(
        dataset,
        batch_size=tc.batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate_fn,
        pin_memory=device.type == "cuda",
        generator=torch.Generator(),
        worker_init_fn=_seed_worker,
    )


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _seed_worker(worker_id: int) -> None:
    """Data-loader workers: numpy and ``random`` follow the worker's torch seed (itself from the epoch)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def _check_same_batches(state: dict, tc: TrainConfig, path: Path) -> None:
    """A resume must keep the batch size: the position in the epoch's sample order is counted in batches."""
    saved = state.get("config", {}).get("train", {}).get("batch_size")
    if saved is not None and saved != tc.batch_size:
        raise ValueError(
            f"--resume: checkpoint {path} was trained with batch size {saved}, this run has {tc.batch_size}; "
            f"resuming would repeat or skip samples (resume with --batch-size {saved})"
        )


# --------------------------------------------------------------------------- the loop


def _train_epochs(
    run: _Run, net: nn.Module, loader: DataLoader, logger: _Logger, stop_at_step: int | None, progress: bool
) -> TrainResult:
    """Trains from where ``run`` stands to the end of the schedule or ``stop_at_step``; a checkpoint
    after each epoch and where the run stops mid-epoch."""
    tc, is_main = run.cfg.train, run.ctx.is_main
    # A run cut short by max_steps shows one bar over its planned steps, not one per epoch.
    shortened = run.total_steps < tc.epochs * run.steps_per_epoch
    step_bar = _progress(progress and is_main and shortened, run.total_steps, run.step, "step")
    try:
        while run.epoch < tc.epochs:
            if run.stopped(stop_at_step):
                return run.result()
            bar = step_bar if step_bar is not None else _progress(
                progress and is_main, run.steps_per_epoch, run.epoch_step, f"epoch {run.epoch + 1}/{tc.epochs}"
            )
            losses = _train_epoch(run, net, loader, logger, bar, stop_at_step)
            if bar is not None and bar is not step_bar:
                bar.close()
            logger.flush_steps()
            if run.epoch_step < run.steps_per_epoch:  # stopped mid-epoch
                run.save(f"step_{run.step}.pth")
                return run.result()
            run.epoch, run.epoch_step = run.epoch + 1, 0
            run.save(f"epoch_{run.epoch}.pth")
            loss = float(np.mean(losses))
            logger.record({"kind": "epoch", "epoch": run.epoch, "step": run.step, "loss": loss, "checkpoint": str(run.last_checkpoint)})
            if stop_at_step is not None and run.step >= stop_at_step:
                return run.result()
    finally:
        if step_bar is not None:
            step_bar.close()
    return TrainResult(run.step, tc.epochs, run.last_checkpoint, run.history)  # the schedule's end


def _train_epoch(run: _Run, net: nn.Module, loader: DataLoader, logger: _Logger, bar, stop_at_step: int | None) -> list[float]:
    """The steps of epoch ``run.epoch`` from ``run.epoch_step`` on, until it ends or the run stops; returns their losses."""
    tc, ctx, epoch = run.cfg.train, run.ctx, run.epoch
    run.sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):  # NuScenesDataset: per-(epoch, item) augmentation draws
        loader.dataset.set_epoch(epoch)
    run.sampler.start = run.epoch_step * tc.batch_size
    loader.generator.manual_seed(tc.seed * 100_003 + epoch)
    net.train()
    losses: list[float] = []
    tic = time.perf_counter()
    for batch in loader:
        batch = batch.to(ctx.device, non_blocking=True)
        lr = run.optimizer.param_groups[0]["lr"]  # the rate this step uses, before the scheduler moves on
        values, grad_norm = _train_step(run, net, batch)
        activity = _step_activity(run.model, ctx)
        run.scheduler.step()
        run.step += 1
        run.epoch_step += 1
        run.history.append(values["loss"])
        losses.append(values["loss"])
        toc = time.perf_counter()
        speed = batch.batch_size * ctx.world_size / max(toc - tic, 1e-9)
        tic = toc
        logger.step(run.step, epoch + 1, lr, values, grad_norm, speed, tc.log_interval, activity)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{speed:.2f}")
        if run.stopped(stop_at_step):
            break
    return losses


def _train_step(run: _Run, net: nn.Module, batch: Batch) -> tuple[dict[str, float], float]:
    """Optimiser step ``run.step + 1`` (the caller moves ``run`` on); returns the rank-averaged losses
    (``loss`` = their sum) and the gradient norm.

    The finiteness check runs on the all-reduced losses, so every rank stops together.
    """
    tc, ctx, optimizer, scaler, step = run.cfg.train, run.ctx, run.optimizer, run.scaler, run.step + 1
    optimizer.zero_grad(set_to_none=True)
    amp_dtype = torch.bfloat16 if tc.amp_dtype == "bfloat16" else torch.float16
    with torch.autocast(device_type=run.params[0].device.type, dtype=amp_dtype, enabled=run.amp):
        losses = net(batch)
    if not isinstance(losses, dict) or not losses:
        raise TypeError(f"model returned {type(losses).__name__} in training mode; expected a non-empty dict of losses")
    loss = sum(losses.values())
    stats = torch.stack([loss.detach().float()] + [v.detach().float().reshape(()) for v in losses.values()])
    stats = all_reduce_sum(stats, ctx) / ctx.world_size
    values = dict(zip(["loss", *losses], stats.tolist()))
    if not all(math.isfinite(v) for v in values.values()):
        raise NonFiniteLossError(step, values, run.last_checkpoint)
    scaler.scale(loss).backward()
    scaler.unscale_(optimizer)
    grad_norm = torch.nn.utils.clip_grad_norm_(run.params, tc.grad_clip)
    if not scaler.is_enabled() and not bool(torch.isfinite(grad_norm)):
        raise NonFiniteLossError(step, {"grad_norm": float(grad_norm)}, run.last_checkpoint)
    scaler.step(optimizer)
    scaler.update()
    return values, float(grad_norm)


def _step_activity(model: nn.Module, ctx: DistContext):
    """The instance-pair counts of the step just done, summed over the ranks (None: no instance modules)."""
    from dgfusion.models.dgfusion.activity import InstanceActivity, has_instance_modules

    if not has_instance_modules(model):
        return None
    activity = InstanceActivity()
    activity.update(model.last_matches)
    activity.counts = all_reduce_sum(activity.counts.to(ctx.device), ctx).cpu()
    return activity


def _progress(enabled: bool, total: int, initial: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, mininterval=1.0, file=sys.stderr)


# --------------------------------------------------------------------------- logging


class _Logger:
    """log.jsonl + TensorBoard on rank 0; step records average the steps since the last one."""

    def __init__(self, work_dir: Path, enabled: bool, resumed_at: int | None):
        """``resumed_at``: the checkpoint's step; what the run logged after it is dropped (it is trained again)."""
        self.enabled = enabled
        self.pending: list[dict[str, Any]] = []
        self.start = time.time()
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter

        work_dir.mkdir(parents=True, exist_ok=True)
        log = work_dir / "log.jsonl"
        if resumed_at is not None and log.is_file():
            _truncate_log(log, resumed_at)
        self.file = open(log, "a")
        # TensorBoard drops events at steps >= purge_step: those after the checkpoint.
        purge = None if resumed_at is None else resumed_at + 1
        if resumed_at is not None:
            _after_earlier_event_files(work_dir / "tensorboard")
        self.writer = SummaryWriter(str(work_dir / "tensorboard"), purge_step=purge)

    def step(
        self, step: int, epoch: int, lr: float, values: dict[str, float], grad_norm: float, speed: float, every: int, activity=None
    ) -> None:
        if not self.enabled:
            return
        self.pending.append(
            {"step": step, "epoch": epoch, "lr": lr, "values": values, "grad_norm": grad_norm, "speed": speed, "activity": activity}
        )
        if len(self.pending) >= max(every, 1):
            self.flush_steps()

    def flush_steps(self) -> None:
        if not self.enabled or not self.pending:
            return
        last = self.pending[-1]
        mean = lambda key: float(np.mean([p[key] for p in self.pending]))  # noqa: E731
        names = [k for k in last["values"] if k != "loss"]
        rec = {
            "kind": "step",
            "step": last["step"],
            "epoch": last["epoch"],
            "lr": last["lr"],
            "loss": float(np.mean([p["values"]["loss"] for p in self.pending])),
            "losses": {k: float(np.mean([p["values"][k] for p in self.pending])) for k in names},
            "grad_norm": mean("grad_norm"),
            "samples_per_s": mean("speed"),
            "time": time.time() - self.start,
        }
        activities = [p["activity"] for p in self.pending if p["activity"] is not None]
        if activities:
            from dgfusion.models.dgfusion.activity import InstanceActivity

            total = InstanceActivity()
            for a in activities:
                total.add(a)
            rec["instances"] = total.summary()
        self.pending = []
        self.record(rec)
        s = rec["step"]
        self.writer.add_scalar("train/loss", rec["loss"], s)
        for k, v in rec["losses"].items():
            self.writer.add_scalar(f"train/{k}", v, s)
        self.writer.add_scalar("train/lr", rec["lr"], s)
        self.writer.add_scalar("train/grad_norm", rec["grad_norm"], s)
        self.writer.add_scalar("train/samples_per_s", rec["samples_per_s"], s)
        for k, v in rec.get("instances", {}).items():
            if k.endswith(("_nonempty", "_mean")):
                self.writer.add_scalar(f"instances/{k}", v, s)

    def record(self, rec: dict[str, Any]) -> None:
        if self.enabled:
            self.file.write(json.dumps(rec) + "\n")
            self.file.flush()

    def close(self) -> None:
        if self.enabled:
            self.flush_steps()
            self.file.close()
            self.writer.close()


def _after_earlier_event_files(log_dir: Path) -> None:
    """Waits until the clock is past the second in which the newest event file of ``log_dir`` was made.

    TensorBoard replays a folder's files in name order. A name is the creation second, then
    host, pid and a per-process counter compared as text (counter 10 sorts before 9), so
    only a later second puts a resumed run's file, and with it the purge, after the old ones.
    """
    seconds = [int(part) for p in log_dir.glob("events.out.tfevents.*") if (part := p.name.split(".")[3]).isdigit()]
    if seconds:
        time.sleep(max(0.0, max(seconds) + 1 - time.time()))


def _truncate_log(log: Path, step: int) -> None:
    """Keeps the records of ``log`` up to ``step`` (a resume trains the later steps again)."""
    kept = [line for line in log.read_text().splitlines() if _record_step(line) <= step]
    log.write_text("".join(line + "\n" for line in kept))


def _record_step(line: str) -> float:
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:
        return -math.inf  # kept as it is; the log's readers report it
    step = rec.get("step") if isinstance(rec, dict) else None
    return step if isinstance(step, (int, float)) else -math.inf


# --------------------------------------------------------------------------- work dir


def _prepare_work_dir(
    work_dir: Path, resume: bool | str | Path, overwrite: bool, stop_at_step: int | None, ctx: DistContext
) -> None:
    """Refuses a start that would mix two runs (:func:`_check_start`); rank 0 then deletes a replaced run
    and what a save killed part-way left. Every rank checks (they all stop alike); no rank writes
    before the DDP set-up syncs them."""
    _check_start(work_dir, resume, overwrite, stop_at_step)
    if ctx.is_main:
        if overwrite:
            _remove_run(work_dir)
        ckpt_io.remove_orphans(work_dir)


def _resume_path(work_dir: Path, resume: bool | str | Path) -> Path:
    """The checkpoint ``resume`` names: ``work_dir/latest.pth`` for ``True``."""
    path = work_dir / ckpt_io.LATEST if resume is True else Path(resume)
    if resume is True and not path.exists():
        raise FileNotFoundError(f"--resume: no checkpoint to resume from ({path} does not exist)")
    return path


def _check_start(work_dir: str | Path, resume: bool | str | Path, overwrite: bool, stop_at_step: int | None) -> None:
    """The checks of a run's start that need neither data nor model, so they fail before any work."""
    at_least("--stop-at-step", stop_at_step, 1)
    if resume and overwrite:
        raise ValueError("--resume continues the run in the work dir and --overwrite replaces it: give one of them")
    previous = _previous_run(Path(work_dir))
    if previous and not (resume or overwrite):
        raise ValueError(
            f"--work-dir {work_dir} already holds a run ({', '.join(p.name for p in previous[:3])}); pass --resume "
            "to continue it, --overwrite to replace it, or a new --work-dir"
        )


def _previous_run(work_dir: Path) -> list[Path]:
    """The checkpoints and the (non-empty) log of an earlier run in ``work_dir``."""
    if not work_dir.is_dir():
        return []
    found = sorted(p for p in work_dir.iterdir() if ckpt_io.CHECKPOINT_NAME.fullmatch(p.name))
    latest, log = work_dir / ckpt_io.LATEST, work_dir / "log.jsonl"
    if latest.is_symlink() or latest.exists():  # a dangling link counts too
        found.append(latest)
    if log.is_file() and log.stat().st_size:
        found.append(log)
    return found


def _remove_run(work_dir: Path) -> None:
    """Deletes what :func:`fit` writes (checkpoints, ``latest.pth``, log, TensorBoard events, ``config.yaml``);
    cached info files and anything else stay."""
    for path in _previous_run(work_dir) + [work_dir / "log.jsonl", work_dir / "config.yaml"]:
        path.unlink(missing_ok=True)
    if (work_dir / "tensorboard").is_dir():
        shutil.rmtree(work_dir / "tensorboard")


# --------------------------------------------------------------------------- building


def train(
    cfg: DetectorConfig,
    data_root: str | Path,
    work_dir: str | Path,
    infos: str | Path | None = None,
    resume: bool | str | Path = False,
    *,
    overwrite: bool = False,
    epochs: int | None = None,
    max_steps: int | None = None,
    batch_size: int | None = None,
    device: str | None = None,
    workers: int | None = None,
    stop_at_step: int | None = None,
    progress: bool = True,
    split: str = "train",
    init_from: str | Path | None = None,
    allow_partial: bool = False,
    init_format: str = "dgfusion",
) -> TrainResult:
    """Builds the detector of ``cfg`` and its training set from ``data_root``, and runs :func:`fit`.

    Overrides (``epochs``, ``max_steps``, ``batch_size``) replace the ``cfg.train``
    values; ``workers`` replaces ``cfg.data.num_workers``. ``resume``, ``overwrite`` and
    ``stop_at_step`` are those of :func:`fit`, checked before the data is read.
    ``init_from``: a checkpoint whose matching weights start this new run
    (:func:`dgfusion.engine.init.init_from` with ``allow_partial`` and ``init_format``);
    its report is printed and logged. With GT-sampling on, the dataset's fade is set
    from the run's length.
    """
    from dgfusion.engine.data import build_dataset
    from dgfusion.models import build_detector

    _check_start(work_dir, resume, overwrite, stop_at_step)
    if init_from is not None and resume:
        raise ValueError("--init-from starts a new run from another run's weights and --resume continues this one: give one of them")
    cfg = apply_overrides(cfg, epochs=epochs, max_steps=max_steps, batch_size=batch_size, workers=workers)
    ctx = init_distributed(device)
    try:
        # rank 0 first: it may write the info file that the other ranks then read
        dataset = None
        if ctx.is_main:
            dataset = build_dataset(cfg, data_root, infos, split=split, training=True, work_dir=Path(work_dir))
        barrier(ctx)
        if dataset is None:
            dataset = build_dataset(cfg, data_root, infos, split=split, training=True, work_dir=Path(work_dir))
        _set_fade(dataset, cfg, ctx.world_size)
        _seed_all(cfg.train.seed)  # identical initial weights on every rank
        model = build_detector(cfg.model)
        records = []
        if init_from is not None:
            from dgfusion.engine.init import init_from as load_initial

            report = load_initial(model, init_from, allow_partial=allow_partial, source_format=init_format)
            if ctx.is_main:
                print(report.table(), flush=True)
            records.append(report.record())
        return fit(
            model, dataset, cfg, work_dir, resume=resume, overwrite=overwrite, ctx=ctx, workers=cfg.data.num_workers,
            stop_at_step=stop_at_step, progress=progress, start_records=records,
        )
    finally:
        cleanup(ctx)


def _set_fade(dataset, cfg: DetectorConfig, world_size: int) -> None:
    """GT-sampling stops for the last ``data.gt_sampling.fade_epochs`` epochs of this run."""
    if getattr(dataset, "gt_sampler", None) is None:
        return
    from dgfusion.data.gt_sampling import gt_sampling_epochs

    steps_per_epoch = math.ceil(math.ceil(len(dataset) / world_size) / cfg.train.batch_size)
    dataset.gt_sampling_epochs = gt_sampling_epochs(cfg, steps_per_epoch)


def apply_overrides(
    cfg: DetectorConfig,
    *,
    epochs: int | None = None,
    max_steps: int | None = None,
    batch_size: int | None = None,
    workers: int | None = None,
) -> DetectorConfig:
    """``cfg`` with the command-line overrides applied (checked like the config itself, errors naming the option)."""
    for option, value in (("--epochs", epochs), ("--max-steps", max_steps), ("--batch-size", batch_size)):
        at_least(option, value, 1)
    at_least("--workers", workers, 0)
    train_over = {k: v for k, v in (("epochs", epochs), ("max_steps", max_steps), ("batch_size", batch_size)) if v is not None}
    over: dict[str, Any] = {"train": train_over} if train_over else {}
    if workers is not None:
        over["data"] = {"num_workers": workers}
    return merge(cfg, over) if over else cfg
