"""DDP on CPU: two gloo processes keep identical gradients and parameters."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp

from engine_toys import ddp_worker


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
