"""Defaults that fit the machine: data-loader workers from the CPUs this process has, and
the progress bar of a step-limited run counting steps of its planned total."""

from __future__ import annotations

import os
import re

import pytest
import torch

from dgfusion.data import config as data_config
from dgfusion.data.config import MAX_DEFAULT_WORKERS, DataConfig, default_num_workers
from dgfusion.engine.train import fit
from engine_toys import ToyDataset, ToyDetector, toy_config

torch.set_num_threads(1)


@pytest.mark.parametrize(("cpus", "workers"), [(1, 1), (2, 2), (3, 3), (64, MAX_DEFAULT_WORKERS)])
def test_default_workers_follow_the_cpus_of_this_process(monkeypatch, cpus, workers):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)), raising=False)
    assert default_num_workers() == workers
    assert DataConfig().num_workers == workers
    assert DataConfig(num_workers=0).num_workers == 0


def test_default_workers_without_an_affinity_api(monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(data_config.os, "cpu_count", lambda: None)
    assert default_num_workers() == 1


def _bars(stderr: str) -> set[str]:
    """The descriptions and counters ``desc: ... n/total`` of the tqdm bars written to stderr."""
    return set(re.findall(r"(step|epoch \d+/\d+): [^\r\n]*?(\d+/\d+)", stderr))


def test_a_step_limited_run_shows_steps_of_its_planned_total(tmp_path, capsys):
    # 8 samples, batch 2: 4 steps an epoch; 3 epochs would be 12 steps, max_steps cuts at 6.
    torch.manual_seed(0)
    fit(ToyDetector(), ToyDataset(8), toy_config(epochs=3, max_steps=6), tmp_path / "a", progress=True)
    bars = _bars(capsys.readouterr().err)
    assert ("step", "6/6") in bars
    assert not any(desc.startswith("epoch") for desc, _ in bars)
    # Without a step limit: one bar per epoch, as before.
    fit(ToyDetector(), ToyDataset(8), toy_config(epochs=2), tmp_path / "b", progress=True)
    bars = _bars(capsys.readouterr().err)
    assert {("epoch 1/2", "4/4"), ("epoch 2/2", "4/4")} <= bars and not any(d == "step" for d, _ in bars)
