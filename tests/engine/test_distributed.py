"""DDP on CPU: two gloo processes keep identical gradients and parameters, read disjoint shards,
and together take the step of one process with their two batches."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp

from dgfusion.engine.train import fit

from engine_toys import LinearToy, ToyDataset, ddp_worker, toy_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_gloo_ranks_stay_identical(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    out.mkdir()
    mp.spawn(ddp_worker, args=(2, _free_port(), str(work), str(out)), nprocs=2, join=True)
    r0, r1 = (torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    # 8 samples split over 2 ranks, batch 2 -> 2 steps per rank.
    assert r0["step"] == r1["step"] == 2
    for name in r0["grads"]:
        assert torch.equal(r0["grads"][name], r1["grads"][name]), name
    # parameters, and buffers (BN statistics, the historical max) once fit re-broadcasts them
    for name in r0["params"]:
        assert torch.equal(r0["params"][name], r1["params"][name]), name
    # rank 1 started from different weights, so equality means rank 0's were broadcast and stepped
    init = torch.load(work / "epoch_1.pth", weights_only=True)["model"]
    assert all(torch.equal(init[k], r0["params"][k]) for k in init)
    # only rank 0 wrote: one checkpoint set, RNG states of both ranks inside it
    assert sorted(p.name for p in work.glob("*.pth")) == ["epoch_1.pth", "latest.pth"]
    assert len(torch.load(work / "epoch_1.pth", weights_only=True)["rng"]) == 2

    # Each rank reads its own shard: per epoch the two ranks' samples are disjoint and cover the set.
    seen = [r0["seen"], r1["seen"]]
    assert len(seen[0]) == len(seen[1]) == 8  # 2 epochs x 4 samples per rank
    for epoch in range(2):
        a, b = (set(s[4 * epoch : 4 * epoch + 4]) for s in seen)
        assert not a & b and a | b == set(range(8)), (epoch, a, b)
    # 2 ranks x batch 2 == 1 rank x batch 4: the same batches (as sets) and the same weights after 4 steps.
    torch.manual_seed(0)
    single, data = LinearToy(), ToyDataset(8, jitter=False)
    initial = {k: v.clone() for k, v in single.state_dict().items()}
    fit(single, data, toy_config(epochs=2, batch_size=4), tmp_path / "single", progress=False)
    for step in range(4):
        assert set(data.seen[4 * step : 4 * step + 4]) == set(seen[0][2 * step : 2 * step + 2]) | set(seen[1][2 * step : 2 * step + 2])
    for name, value in single.state_dict().items():
        torch.testing.assert_close(r0["linear"][name], value, rtol=1e-5, atol=1e-6)
        assert not torch.equal(value, initial[name])  # it trained
