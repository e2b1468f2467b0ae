"""The training loop on a toy detector: exact resume, checkpoints, logs, non-finite losses, schedule."""

from __future__ import annotations

import json
import math
import os

import pytest
import torch

from dgfusion.config import DetectorConfig
from dgfusion.engine import checkpoint as ckpt_io
from dgfusion.engine.optim import build_scheduler, lr_factor
from dgfusion.engine.train import NonFiniteLossError, fit
from engine_toys import ToyDataset, ToyDetector, toy_config, train_until_killed

torch.set_num_threads(1)


def _run(work_dir, **kw):
    torch.manual_seed(0)
    model = ToyDetector()
    result = fit(model, ToyDataset(8), toy_config(), work_dir, progress=False, **kw)
    return model, result


def _state_equal(a: dict, b: dict) -> list[str]:
    return [k for k in a if not torch.equal(a[k], b[k])]


def test_resume_is_exact_mid_epoch_and_at_epoch_boundary(tmp_path):
    # 8 samples, batch 2 -> 4 steps per epoch, 2 epochs.
    straight, full = _run(tmp_path / "a")
    assert full.step == 8
    # Interrupt mid-epoch (3), at the epoch boundary (4), mid-epoch of epoch 2 (6), then finish.
    parts = []
    for stop in (3, 4, 6, None):
        model, result = _run(tmp_path / "b", resume=bool(parts), stop_at_step=stop)
        parts.append(result)
    assert [p.step for p in parts] == [3, 4, 6, 8]
    assert _state_equal(straight.state_dict(), model.state_dict()) == []
    assert float(model.historical_max) > 0  # the buffer was trained and restored, not left at 0
    assert sum((p.losses for p in parts), []) == full.losses  # every step saw the same batch and RNG
    a = ckpt_io.load_checkpoint(tmp_path / "a" / "epoch_2.pth")
    b = ckpt_io.load_checkpoint(tmp_path / "b" / "epoch_2.pth")
    for key in ("step", "epoch", "epoch_step"):
        assert a[key] == b[key]
    exp_a, exp_b = a["optimizer"]["state"], b["optimizer"]["state"]
    assert all(torch.equal(exp_a[i]["exp_avg_sq"], exp_b[i]["exp_avg_sq"]) for i in exp_a)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 8


def test_checkpoints_latest_pointer_and_logs(tmp_path):
    _, result = _run(tmp_path, stop_at_step=3)
    assert result.checkpoint == tmp_path / "step_3.pth"
    assert os.path.realpath(tmp_path / "latest.pth") == str((tmp_path / "step_3.pth").resolve())
    _run(tmp_path, resume=True)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert {"epoch_1.pth", "epoch_2.pth", "step_3.pth", "latest.pth", "config.yaml", "log.jsonl", "tensorboard"} == set(names)
    assert os.path.realpath(tmp_path / "latest.pth") == str((tmp_path / "epoch_2.pth").resolve())
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if r["kind"] == "step"]
    assert steps == list(range(1, 9))  # log_interval 1, resumed run appends
    assert [r["epoch"] for r in records if r["kind"] == "epoch"] == [1, 2]
    rec = records[0]
    assert set(rec["losses"]) == {"loss_l1", "loss_aux"}
    assert rec["loss"] == pytest.approx(rec["losses"]["loss_l1"] + rec["losses"]["loss_aux"], rel=1e-6)
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tensorboard").iterdir())
    ckpt = ckpt_io.load_checkpoint(tmp_path / "latest.pth")
    assert ckpt["config_name"] == "toy" and ckpt["epoch"] == 2 and ckpt["epoch_step"] == 0


def _tensorboard_steps(work_dir, tag="train/loss") -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(work_dir / "tensorboard"))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def _next_event_file_counter_before_a_new_digit(scratch) -> None:
    """Creates TensorBoard writers until the next one's per-process counter is 10^k - 2, so the three
    runs below get 10^k - 2, 10^k - 1 and 10^k, whose file names (in the same second) sort out of order."""
    from torch.utils.tensorboard import SummaryWriter

    while True:
        writer = SummaryWriter(str(scratch))
        writer.close()
        uid = int(next(scratch.iterdir()).name.rsplit(".", 1)[1])
        for f in scratch.iterdir():
            f.unlink()
        if str(uid + 3) == "1" + "0" * len(str(uid + 1)):
            return


def test_logs_after_a_resume_hold_each_step_once_with_the_rate_it_used(tmp_path):
    # Whatever ran before in this process: the event files' counters cross a power of ten here.
    _next_event_file_counter_before_a_new_digit(tmp_path / "scratch")
    _run(tmp_path, stop_at_step=3)
    _run(tmp_path, resume=True, stop_at_step=5)  # steps 4 and 5 logged, then "crash" back to step 3
    _run(tmp_path, resume=tmp_path / "step_3.pth")
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if r["kind"] == "step"]
    assert steps == list(range(1, 9))  # 4 and 5 once: the resumed run trained them again
    assert _tensorboard_steps(tmp_path) == list(range(1, 9))  # step 3, logged before its checkpoint, kept
    tc = toy_config().train
    used = [tc.lr * lr_factor(s - 1, 8, tc) for s in steps]  # step s runs with the factor of index s - 1
    assert [r["lr"] for r in records if r["kind"] == "step"] == pytest.approx(used, rel=1e-12)


def test_resuming_with_another_batch_size_is_refused(tmp_path):
    _run(tmp_path, stop_at_step=1)
    torch.manual_seed(0)
    with pytest.raises(ValueError, match=r"trained with batch size 2, this run has 4.*--batch-size 2"):
        fit(ToyDetector(), ToyDataset(8), toy_config(batch_size=4), tmp_path, resume=True, progress=False)


def test_a_work_dir_with_a_run_needs_resume_or_overwrite(tmp_path):
    _run(tmp_path, stop_at_step=3)
    (tmp_path / "notes.txt").write_text("mine")
    before = (tmp_path / "log.jsonl").read_text()
    with pytest.raises(ValueError, match=r"already holds a run \(step_3\.pth, latest\.pth, log\.jsonl\); pass --resume"):
        _run(tmp_path)
    assert (tmp_path / "log.jsonl").read_text() == before  # refused before writing anything
    with pytest.raises(ValueError, match="give one of them"):
        _run(tmp_path, resume=True, overwrite=True)
    _, result = _run(tmp_path, overwrite=True)
    assert result.step == 8
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"epoch_1.pth", "epoch_2.pth", "latest.pth", "config.yaml", "log.jsonl", "tensorboard", "notes.txt"}
    steps = [json.loads(line)["step"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert steps[0] == 1 and len(steps) == 8 + 2  # one run: 8 step records and 2 epoch records
    assert len(list((tmp_path / "tensorboard").iterdir())) == 1


def test_an_empty_log_of_a_failed_start_is_no_run(tmp_path):
    (tmp_path / "log.jsonl").write_text("")
    assert _run(tmp_path, stop_at_step=1)[1].step == 1


@pytest.mark.parametrize("stop", [0, -1])
def test_stop_at_step_below_one_is_refused(tmp_path, stop):
    with pytest.raises(ValueError, match=f"--stop-at-step must be >= 1, got {stop}"):
        _run(tmp_path, stop_at_step=stop)
    assert not tmp_path.joinpath("log.jsonl").exists()


def test_non_finite_loss_stops_without_writing_nan_weights(tmp_path):
    torch.manual_seed(0)
    model = ToyDetector(nan_at_call=6)  # step 6, in epoch 2
    with pytest.raises(NonFiniteLossError, match=r"step 6 \(.*loss_l1=nan") as err:
        fit(model, ToyDataset(8), toy_config(), tmp_path, progress=False)
    assert err.value.last_checkpoint == tmp_path / "epoch_1.pth"
    assert sorted(p.name for p in tmp_path.glob("*.pth")) == ["epoch_1.pth", "latest.pth"]
    assert all(torch.isfinite(v).all() for v in model.state_dict().values() if v.is_floating_point())


def test_assert_finite_refuses_nan_weights():
    model = ToyDetector()
    with torch.no_grad():
        model.net[0].weight[0, 0] = float("inf")
    with pytest.raises(FloatingPointError, match="net.0.weight"):
        ckpt_io.assert_finite(model)


def test_checkpoint_of_another_model_names_the_mismatch(tmp_path):
    _run(tmp_path, stop_at_step=1)
    other = ToyDetector(hidden=4)
    other.extra = torch.nn.Linear(2, 2)
    with pytest.raises(ValueError) as err:
        ckpt_io.load_model_weights(other, tmp_path / "latest.pth", "other")
    msg = str(err.value)
    assert "config 'toy'" in msg and "'other'" in msg
    assert "missing keys: extra.bias, extra.weight" in msg
    assert "net.0.weight: checkpoint (8, 5) vs model (4, 5)" in msg


def test_missing_checkpoints_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ckpt_io.load_checkpoint(tmp_path / "nope.pth")
    with pytest.raises(FileNotFoundError, match="latest.pth"):
        _run(tmp_path, resume=True)
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(ValueError, match=r"junk.pth could not be read \(\w+Error: "):  # the cause's type, even when its text is bare
        ckpt_io.load_checkpoint(tmp_path / "junk.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty.pth could not be read \(\w+Error"):
        ckpt_io.load_checkpoint(tmp_path / "empty.pth")


def test_atomic_save_leaves_old_file_on_failure(tmp_path):
    path = ckpt_io.save_checkpoint({"model": {"w": torch.ones(2)}}, tmp_path / "c.pth")

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        ckpt_io.save_checkpoint({"model": {}, "bad": Unpicklable()}, path)
    assert torch.equal(ckpt_io.load_checkpoint(path)["model"]["w"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["c.pth"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict:
    """The toy's weights after the 8 steps of an uninterrupted run."""
    model, result = _run(tmp_path_factory.mktemp("straight"))
    assert result.step == 8
    return model.state_dict()


def _files(work_dir) -> set[str]:
    return {p.name for p in work_dir.iterdir()}


def _points_at(work_dir, name: str) -> bool:
    return os.path.realpath(work_dir / "latest.pth") == str((work_dir / name).resolve())


@pytest.mark.parametrize("stage, seed", [("write", 1), ("rename", 0), ("latest", 0)])
def test_a_save_killed_part_way_leaves_the_last_checkpoint_and_resumes_exactly(tmp_path, straight, stage, seed):
    """A forked child SIGKILLed while it saves epoch_2.pth (see engine_toys.train_until_killed)."""
    import multiprocessing
    import signal

    work = tmp_path / "run"
    child = multiprocessing.get_context("fork").Process(target=train_until_killed, args=(str(work), stage, seed))
    child.start()
    child.join(timeout=300)
    assert child.exitcode == -signal.SIGKILL
    orphans = sorted(p.name for p in work.glob(".epoch_2.pth.tmp*"))
    if stage == "latest":  # renamed: a complete epoch_2.pth that latest.pth does not name yet
        assert not orphans and ckpt_io.load_checkpoint(work / "epoch_2.pth")["step"] == 8
    else:
        assert orphans == [f".epoch_2.pth.tmp{child.pid}"] and "epoch_2.pth" not in _files(work)
    assert _points_at(work, "epoch_1.pth") and ckpt_io.load_checkpoint(work / "latest.pth")["step"] == 4
    model, result = _run(work, resume=True)
    assert result.step == 8 and _points_at(work, "epoch_2.pth")
    assert _state_equal(straight, model.state_dict()) == []
    assert not [n for n in _files(work) if ".tmp" in n]


def test_a_save_that_raises_part_way_keeps_the_last_checkpoint(tmp_path, straight, monkeypatch):
    real_save = torch.save

    def fail_at_epoch_2(obj, f, *args, **kwargs):
        if ".epoch_2.pth.tmp" in str(getattr(f, "name", "")):
            f.write(b"\x80\x02half")
            raise OSError("no space left on device")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", fail_at_epoch_2)
    with pytest.raises(OSError, match="no space left"):
        _run(tmp_path)
    monkeypatch.undo()
    assert _points_at(tmp_path, "epoch_1.pth") and not [n for n in _files(tmp_path) if ".tmp" in n or n == "epoch_2.pth"]
    model, result = _run(tmp_path, resume=True)
    assert result.step == 8 and _state_equal(straight, model.state_dict()) == []


def test_orphaned_temporaries_are_removed_when_a_run_starts_or_overwrites(tmp_path):
    for work, kw in ((tmp_path / "fresh", {}), (tmp_path / "old", {"overwrite": True})):
        if kw:
            _run(work, stop_at_step=1)
        work.mkdir(exist_ok=True)
        for name in (".epoch_3.pth.tmp999999", ".step_2.pth.tmp12", ".latest.pth.tmp7"):
            (work / name).write_bytes(b"half")
        (work / ".notes.txt.tmp5").write_text("not ours")
        _run(work, stop_at_step=1, **kw)
        assert [n for n in _files(work) if ".tmp" in n] == [".notes.txt.tmp5"]


def test_rng_state_roundtrip():
    import random

    import numpy as np

    state = ckpt_io.capture_rng_state()
    first = (random.random(), np.random.rand(), torch.rand(1).item())
    ckpt_io.restore_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == first


def test_lr_schedule_warmup_then_cosine():
    cfg = DetectorConfig().train
    cfg.warmup_steps, cfg.warmup_ratio, cfg.min_lr_ratio = 10, 0.2, 0.01
    assert lr_factor(0, 110, cfg) == pytest.approx(0.2)
    assert lr_factor(5, 110, cfg) == pytest.approx(0.6)
    assert lr_factor(10, 110, cfg) == pytest.approx(1.0)
    # cosine half-way between the warm-up end (10) and the end (110)
    assert lr_factor(60, 110, cfg) == pytest.approx(0.01 + 0.99 * 0.5)
    assert lr_factor(110, 110, cfg) == pytest.approx(0.01)
    tail = [lr_factor(s, 110, cfg) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(tail, tail[1:]))
    # the scheduler applies the factor per optimiser step
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    sched = build_scheduler(opt, cfg, 110)
    for _ in range(5):
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.6)
    assert math.isclose(lr_factor(3, 3, cfg), 0.01)  # warm-up capped by a short run


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_amp_on_cuda_trains_and_resumes(tmp_path, dtype):
    from dgfusion.engine.distributed import init_distributed

    ctx = init_distributed("cuda")
    cfg = toy_config(amp=True, amp_dtype=dtype)
    runs = []
    for work, stops in ((tmp_path / "a", (None,)), (tmp_path / "b", (3, None))):
        for i, stop in enumerate(stops):
            torch.manual_seed(0)
            model = ToyDetector()
            result = fit(model, ToyDataset(8), cfg, work, ctx=ctx, resume=i > 0, stop_at_step=stop, progress=False)
        runs.append((model, result))
    (a, ra), (b, rb) = runs
    assert ra.step == rb.step == 8 and all(math.isfinite(v) for v in ra.losses)
    scaler = ckpt_io.load_checkpoint(tmp_path / "a" / "latest.pth")["scaler"]
    assert bool(scaler) == (dtype == "float16")  # a GradScaler only for float16
    # CUDA kernels may reduce in a different order between runs: close, not bit-equal
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.allclose(sa[k].float(), sb[k].float(), atol=1e-4) for k in sa)
