"""A small-budget run of the op fuzzer (``scripts/fuzz.py``; long runs: ``--minutes N``).

Every public op gets random shapes (0 and huge included), dtypes, layouts, read-only
arrays, NaN/inf and wrong ranks in a child process: none may crash it, raise anything
but ``ValueError``/``TypeError``/``MemoryError``, or raise another type on torch input
than on numpy input.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dgfusion import ops

from conftest import REPO_ROOT

SCRIPT = REPO_ROOT / "scripts" / "fuzz.py"


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("dgfusion_fuzz", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_public_op_has_a_case_generator(fuzz):
    functions = {name for name in ops.__all__ if callable(getattr(ops, name)) and name[0].islower()}
    assert functions == set(fuzz.CASES)


def test_cases_are_reproducible_from_their_spec(fuzz):
    import numpy as np

    for op in fuzz.CASES:
        for seed in range(20):
            spec = fuzz.make_case(op, seed)
            assert spec == fuzz.make_case(op, seed)
            assert json.loads(json.dumps(spec)) == spec  # a reproducer file holds it all
            try:
                a, b = fuzz.build(spec, "numpy"), fuzz.build(spec, "numpy")
            except Exception:
                continue  # an input numpy cannot make (the worker skips it)
            for x, y in zip(a[0], b[0]):
                if isinstance(x, np.ndarray):
                    assert x.dtype == y.dtype and x.strides == y.strides and x.flags.writeable == y.flags.writeable
                    np.testing.assert_array_equal(x, y)  # (NaNs compare equal here)


def test_small_budget_finds_no_crash_and_no_unclean_exception(fuzz, tmp_path):
    # The harness's own crash probe (an abort) runs early: the worker that dies is
    # replaced, the case is written as a reproducer, and the other cases run on.
    probe = {"op": "_crash_probe", "args": [], "kwargs": {}, "grad": False}
    specs = [fuzz.make_case(op, seed) for seed in range(40) for op in fuzz.CASES]
    summary = fuzz.fuzz([], seconds=240, seed=0, out=tmp_path, specs=specs[:5] + [probe] + specs[5:])
    assert summary.pop("_crash_probe") == {"cases": 1, "crashes": 1}
    print(fuzz.table(summary))
    assert set(summary) == set(fuzz.CASES)
    for op, counts in summary.items():
        assert counts["cases"] > 10, op
        assert counts.get("crashes", 0) == 0, (op, sorted(tmp_path.glob(f"crash-{op}-*")))
        assert counts.get("other", 0) == 0, (op, sorted(tmp_path.glob(f"other-{op}-*")))
        assert counts.get("mismatches", 0) == 0, (op, sorted(tmp_path.glob(f"mismatch-{op}-*")))
    # The cases reach the kernels (not only the argument checks) and the torch path.
    assert all(summary[op].get("ok", 0) > 0 for op in summary)
    assert sum(c.get("torch_runs", 0) for c in summary.values()) > 0
    # The reproducer replays the crash itself.
    (reproducer,) = tmp_path.glob("crash-_crash_probe-*.json")
    saved = json.loads(reproducer.read_text())
    assert saved["spec"] == probe and saved["detail"] == f"killed by signal {int(signal.SIGABRT)}"
    replay = subprocess.run([sys.executable, str(SCRIPT), "--replay", str(reproducer)], capture_output=True, timeout=120)
    assert replay.returncode == -signal.SIGABRT
