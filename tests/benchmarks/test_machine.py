"""``benchmarks/machine.py``: every table's header names the OpenMP wait policy, and tables with
rows of several threads say why those rows may understate the threads unless OpenMP threads sleep."""

from __future__ import annotations

import importlib.util

import pytest

from conftest import REPO_ROOT


@pytest.fixture(scope="module")
def machine():
    spec = importlib.util.spec_from_file_location("bench_machine", REPO_ROOT / "benchmarks" / "machine.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _set_policy(monkeypatch, value: str | None) -> None:
    if value is None:
        monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    else:
        monkeypatch.setenv("OMP_WAIT_POLICY", value)


@pytest.mark.parametrize(("value", "shown"), [(None, "unset"), ("", "unset"), (" PASSIVE ", "PASSIVE"), ("active", "active")])
def test_header_names_the_wait_policy(machine, monkeypatch, value, shown):
    _set_policy(monkeypatch, value)
    assert machine.header().endswith(f"OMP_WAIT_POLICY {shown}")


@pytest.mark.parametrize(
    ("value", "threads", "noted"),
    [(None, [1], False), (None, [1, 2], True), ("active", [2], True), ("passive", [1, 2], False), ("PASSIVE", [4], False),
     (None, [], False)],
)
def test_spin_note_only_for_threaded_rows_with_spinning_openmp(machine, monkeypatch, value, threads, noted):
    _set_policy(monkeypatch, value)
    note = machine.spin_note(threads)
    assert (note is not None) == noted
    if noted:
        assert "OMP_WAIT_POLICY=PASSIVE" in note
