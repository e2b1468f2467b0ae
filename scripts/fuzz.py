#!/usr/bin/env python3
"""Fuzzes every op of ``dgfusion.ops`` in a child process; writes each crash as a reproducer.

    python scripts/fuzz.py --minutes 30 [--seed 0] [--ops voxelize,nms_bev] [--out fuzz_out]
    python scripts/fuzz.py --replay fuzz_out/crash-voxelize-1a2b3c4d.json

A case is a JSON *spec*: the op and a description of each argument (shape, dtype,
layout, read-only flag, value mix and the seed of its values, or a plain value), so a
case is small to store however large its arrays, and the same spec rebuilds the same
inputs. Most cases are valid calls with zero to three mutations (a dtype, a rank, a
zero or huge dimension, a strided / transposed / broadcast / read-only layout,
NaN / inf values, a mismatched length, a non-array, an absurd count), so the kernels
are reached, not just the argument checks.

Each case runs on numpy inputs and, when every array converts, again on torch
tensors (with a backward pass for the differentiable scatter); the two must raise the
same exception type. A case ends as ``ok``, a *clean* error (``ValueError``,
``TypeError``, ``MemoryError``), an *other* exception (any other type, pyo3's
``PanicException`` included) or a *crash* (the worker died: segfault, abort, out of
memory, or it ran past ``--case-timeout``). The worker's address space is capped at
its size after the imports plus ``--memory-gb``, so an output too large to allocate
is refused (a ``MemoryError``) instead of filling the machine. Every crash, the first
case of each distinct other exception and the first five numpy/torch mismatches of an
op are written to ``--out`` as reproducer specs (``--replay`` runs one in this process,
so the failure shows itself). At the end a table of counts per op is printed and
written to ``--out/summary.json``: ``cases`` specs run, ``ok`` / ``clean`` / ``other``
outcomes of the numpy and torch runs together, ``torch_runs``, ``mismatches``. The exit
status is 1 when there was a crash, an other exception or a mismatch.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import random
import resource
import select
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

CLEAN = ("ValueError", "TypeError", "MemoryError")
DTYPES = ["float32", "float64", "float16", "int32", "int64", "uint8", "uint64", "bool", "complex64"]
LAYOUTS = ["c", "f", "transposed", "step", "reversed", "broadcast"]
#: Dimensions for mutations; the huge ones only appear beside a zero (the array stays empty).
HUGE_DIMS = [2**31, 2**32 + 1, 2**40, 2**52, 2**60, 2**62]
WEIRD_COUNTS = [-1, 0, 1, 2, 3, 7, 2**31, 2**32, 2**53, 2**60, 2**62, 2**63 - 1, 2**63, 2**64, 10**18, 1.5, "nan", "inf", True, None, "3"]
WEIRD_REALS = [0.0, -0.0, 0.5, 1.0, -1.0, 1e30, -1e30, 1e-30, "nan", "inf", "-inf", None, "x", True, 2**70]
NON_ARRAYS = [None, "abc", 3, 2.5, [[1.0, 2.0], [3.0]], {"a": 1}, [], [[]]]
#: The most values one generated array holds (cases stay fast).
MAX_VALUES = 300_000


# --- specs ---------------------------------------------------------------------------


def array(rng: random.Random, shape: list[int], dtype: str = "float32", values: str = "normal", scale: float = 1.0) -> dict:
    """The spec of a numeric array with a fresh value seed."""
    return {"array": {"shape": shape, "dtype": dtype, "values": values, "scale": scale, "seed": rng.randrange(2**31), "layout": "c", "readonly": False}}


def value(v: Any) -> dict:
    """The spec of a plain value; ``"nan"``/``"inf"``/``"-inf"`` strings stand for floats."""
    return {"value": v}


def boxes(rng: random.Random, n: int, cols: int = 7, spread: float = 10.0) -> dict:
    return array(rng, [n, cols], values="boxes", scale=spread)


def voxel_case(rng: random.Random, dynamic: bool) -> dict:
    n = rng.choice([0, 1, 5, 100, 2000])
    f = rng.choice([3, 4, 5, 9])
    args = [array(rng, [n, f], values="uniform", scale=rng.choice([1.0, 4.0, 100.0])), value([0.5, 0.5, 0.5]), value([-2.0, -2.0, -2.0, 2.0, 2.0, 2.0])]
    if rng.random() < 0.3:
        args[1] = value([rng.choice([0.01, 0.1, 1.0, 10.0, 1e-6]) for _ in range(3)])
    if not dynamic:
        args += [value(rng.choice([1, 5, 32, 100])), value(rng.choice([0, 1, 10, 1000, 100_000]))]
    return {"args": args}


def iou_case(rng: random.Random, aligned: bool) -> dict:
    n = rng.choice([0, 1, 3, 50, 300])
    m = n if aligned else rng.choice([0, 1, 4, 60])
    if rng.random() < 0.02:  # a matrix beyond the worker's memory: a MemoryError
        n = m = 40_000
    return {"args": [boxes(rng, n, rng.choice([7, 9])), boxes(rng, m, rng.choice([7, 9]))]}


def nms_case(rng: random.Random) -> dict:
    n = rng.choice([0, 1, 5, 200])
    kwargs = {"pre_max_size": value(rng.choice([None, 0, 3, 1000])), "post_max_size": value(rng.choice([None, 0, 2, 500]))}
    return {"args": [boxes(rng, n, spread=3.0), array(rng, [n]), value(rng.choice([0.0, 0.1, 0.5, 1.0]))], "kwargs": kwargs}


def circle_nms_case(rng: random.Random) -> dict:
    n = rng.choice([0, 1, 5, 300])
    return {"args": [array(rng, [n, 2], scale=5.0), array(rng, [n]), value(rng.choice([0.0, 0.5, 2.0]))], "kwargs": {"post_max_size": value(rng.choice([None, 0, 3]))}}


def peaks_case(rng: random.Random) -> dict:
    c, h, w = rng.choice([1, 2, 5]), rng.choice([1, 4, 17]), rng.choice([1, 3, 16])
    shape = rng.choice([[h, w], [c, h, w], [2, c, h, w]])
    c = 1 if len(shape) == 2 else c
    groups = None
    if rng.random() < 0.5:
        cuts = sorted(rng.sample(range(1, c), rng.randint(0, c - 1))) if c > 1 else []
        groups = [b - a for a, b in zip([0] + cuts, cuts + [c])]
    kwargs = {"min_logit": value(rng.choice([-math.inf, 0.0, -1.0])), "groups": value(groups)}
    return {"args": [array(rng, shape, values=rng.choice(["normal", "levels"])), value(rng.choice([1, 3, 5])), value(rng.choice([0, 1, 10, 500]))], "kwargs": kwargs}


def sample_case(rng: random.Random) -> dict:
    c, h, w, m = rng.choice([1, 3, 8]), rng.choice([1, 5, 20]), rng.choice([1, 6, 20]), rng.choice([0, 1, 10, 500])
    if rng.random() < 0.02:  # (M, C) samples beyond the worker's memory: a MemoryError
        c, h, w, m = 50_000, 1, 1, 50_000
    bev = array(rng, [c, h, w])
    if rng.random() < 0.3:
        bev["array"]["layout"] = "channels_last"
    return {"args": [bev, array(rng, [m], "float64", "uniform", h + 2.0), array(rng, [m], "float64", "uniform", w + 2.0)]}


def match_case(rng: random.Random) -> dict:
    nl, nc = rng.choice([0, 1, 4, 30]), rng.choice([0, 1, 5, 30])
    dl, dc = rng.choice([1, 8, 64]), rng.choice([1, 8, 33])
    grouping = rng.choice(["cbgs", "collision", "none", [0, 0, 1, 1, 2, 2, 3, 3, 4, 4], "bogus"])
    args = [boxes(rng, nl, spread=3.0), boxes(rng, nc, spread=3.0), array(rng, [nl, dl]), array(rng, [nc, dc]),
            array(rng, [nl], "int64", "labels"), array(rng, [nc], "int64", "labels")]
    return {"args": args, "kwargs": {"iou_threshold": value(rng.choice([0.0, 0.1, 0.5, 0.7])), "grouping": value(grouping)}}


def scatter_case(rng: random.Random) -> dict:
    c, h, w, k = rng.choice([1, 2, 16]), rng.choice([1, 4, 30]), rng.choice([1, 5, 30]), rng.choice([0, 1, 7, 300])
    dtype = rng.choice(["float32", "float64"])
    args = [array(rng, [c, h, w], dtype), array(rng, [k], "float64", "uniform", h + 2.0), array(rng, [k], "float64", "uniform", w + 2.0),
            array(rng, [k, c], dtype), array(rng, [k], dtype)]
    return {"args": args, "grad": rng.random() < 0.5}


def depth_case(rng: random.Random) -> dict:
    n, f, k = rng.choice([0, 1, 10, 2000]), rng.choice([3, 4, 5]), rng.choice([0, 1, 6])
    size = rng.choice([[1, 1], [8, 16], [64, 176], [0, 5], [20_000, 20_000], [2**40, 2**40]])  # the last two: too large
    return {"args": [array(rng, [n, f], values="uniform", scale=40.0), array(rng, [k, 4, 4], scale=100.0), value(size)]}


def threads_case(rng: random.Random) -> dict:
    return {"args": [value(rng.choice([1, 2, 1, 3, 0, -1, 1024, 1025, 2**63, 2**64, 1.5, "2", None, True]))]}


CASES = {
    "voxelize": lambda rng: voxel_case(rng, dynamic=False),
    "dynamic_voxelize": lambda rng: voxel_case(rng, dynamic=True),
    "boxes_iou_bev": lambda rng: iou_case(rng, aligned=False),
    "boxes_iou_3d": lambda rng: iou_case(rng, aligned=False),
    "boxes_iou_bev_aligned": lambda rng: iou_case(rng, aligned=True),
    "nms_bev": nms_case,
    "circle_nms": circle_nms_case,
    "heatmap_peaks": peaks_case,
    "bilinear_sample": sample_case,
    "match_instances": match_case,
    "four_neighbour_scatter": scatter_case,
    "set_num_threads": threads_case,
    "get_num_threads": lambda rng: {"args": []},
    "points_to_depth_maps": depth_case,
    "simd_path": lambda rng: {"args": []},
    "simd_paths": lambda rng: {"args": []},
    "simd_kernels": lambda rng: {"args": []},
}


def mutate_array(rng: random.Random, spec: dict) -> dict:
    a = dict(spec["array"])
    kind = rng.choice(["dtype", "rank", "zero", "huge", "layout", "readonly", "nan", "inf", "extreme", "resize", "non_array"])
    shape = list(a["shape"])
    if kind == "dtype":
        a["dtype"] = rng.choice(DTYPES + ["object", "str"])
    elif kind == "rank":
        if shape and rng.random() < 0.5:
            shape.pop(rng.randrange(len(shape)))
        else:
            shape.insert(rng.randrange(len(shape) + 1), rng.choice([0, 1, 2, 3]))
    elif kind == "zero" and shape:
        shape[rng.randrange(len(shape))] = 0
    elif kind == "huge":
        if not shape:
            shape = [0]
        i = rng.randrange(len(shape))
        shape[i] = 0
        j = rng.randrange(len(shape))
        if j != i:
            shape[j] = rng.choice(HUGE_DIMS)
        else:
            shape.insert(rng.randrange(len(shape) + 1), rng.choice(HUGE_DIMS))
    elif kind == "layout":
        a["layout"] = rng.choice(LAYOUTS)
    elif kind == "readonly":
        a["readonly"] = True
    elif kind in ("nan", "inf", "extreme"):
        a["values"] = kind
    elif kind == "resize" and shape:
        i = rng.randrange(len(shape))
        shape[i] = rng.choice([0, 1, 2, shape[i] + 1, max(shape[i] - 1, 0), 7, 33])
    elif kind == "non_array":
        return value(rng.choice(NON_ARRAYS))
    a["shape"] = shape
    return {"array": a}


def mutate(rng: random.Random, case: dict) -> None:
    """One random change to one argument of ``case`` (in place)."""
    slots = [("args", i) for i in range(len(case["args"]))] + [("kwargs", k) for k in case.get("kwargs", {})]
    if not slots:
        return
    where, key = rng.choice(slots)
    spec = case[where][key]
    if "array" in spec:
        case[where][key] = mutate_array(rng, spec)
    elif isinstance(spec["value"], list) and spec["value"] and rng.random() < 0.5:
        v = list(spec["value"])
        v[rng.randrange(len(v))] = rng.choice(WEIRD_REALS)
        case[where][key] = value(v if rng.random() < 0.8 else v[:-1])
    else:
        case[where][key] = value(rng.choice(WEIRD_COUNTS + WEIRD_REALS + NON_ARRAYS))


def make_case(op: str, seed: int) -> dict:
    """The spec of case ``seed`` of ``op``: a valid call with 0-3 mutations."""
    rng = random.Random(f"{op}:{seed}")
    case = {"op": op, "args": [], "kwargs": {}, "grad": False, **CASES[op](rng)}
    for _ in range(rng.choices([0, 1, 2, 3], [0.3, 0.4, 0.2, 0.1])[0]):
        mutate(rng, case)
    return case


# --- building inputs -----------------------------------------------------------------


def plain(v: Any) -> Any:
    if isinstance(v, str) and v in ("nan", "inf", "-inf"):
        return float(v)
    if isinstance(v, list):
        return [plain(x) for x in v]
    return v


def values_of(a: dict, shape: list[int]):
    import numpy as np

    rng = np.random.default_rng(a["seed"])
    n = math.prod(shape)
    kind, scale = a["values"], a["scale"]
    if kind == "uniform":
        x = rng.uniform(-2.0, scale, n)
    elif kind == "boxes":
        cols = max(shape[-1], 1) if shape else 1
        x = rng.normal(0, scale, (n // cols, cols))
        if x.shape[1] >= 7:
            x[:, 3:6] = np.abs(x[:, 3:6]) / scale * 2 + 0.1
            x[:, 6] = rng.uniform(-4, 4, x.shape[0])
        x = x.reshape(-1)[:n]
        x = np.concatenate([x, np.zeros(n - x.size)])
    elif kind == "labels":
        x = rng.integers(0, 10, n)
    elif kind == "levels":
        x = rng.integers(0, 4, n).astype(np.float64)
    elif kind == "nan":
        x = np.where(rng.random(n) < 0.2, np.nan, rng.normal(0, 1, n))
    elif kind == "inf":
        x = np.where(rng.random(n) < 0.2, rng.choice([np.inf, -np.inf], n), rng.normal(0, 1, n))
    elif kind == "extreme":
        x = rng.choice([3.4e38, -3.4e38, 1e300, -1e-45, 0.0, 2.0**63], n)
    else:
        x = rng.normal(0, scale, n)
    return x


def build_array(a: dict, backend: str):
    """The array of spec ``a`` as numpy, or as torch (``None`` when torch has no such dtype)."""
    import numpy as np

    shape, layout = list(a["shape"]), a["layout"]
    base_shape = list(shape)
    if layout == "transposed":
        base_shape = base_shape[::-1]
    elif layout == "step" and shape:
        base_shape[-1] = base_shape[-1] * 2
    elif layout == "broadcast" and shape:
        base_shape[0] = 1
    elif layout == "channels_last" and len(shape) == 3:
        base_shape = [shape[1], shape[2], shape[0]]
    n = 0 if 0 in base_shape else math.prod(base_shape)
    if n > MAX_VALUES:
        raise _Skip
    raw = values_of(a, base_shape if n else [0])
    dtype = a["dtype"]
    if dtype == "str":
        arr = raw.astype(str).reshape(base_shape)
    elif dtype == "object":
        arr = raw.astype(object).reshape(base_shape)
    else:
        with np.errstate(all="ignore"):
            arr = raw.astype(dtype).reshape(base_shape)
    if backend == "torch":
        import torch

        if dtype in ("str", "object"):
            return None
        t = torch.from_numpy(arr.copy())
        if layout == "transposed":
            t = t.permute(*reversed(range(t.dim())))
        elif layout == "step" and shape:
            t = t[..., ::2]
        elif layout == "reversed" and shape:
            t = t.flip(0)
        elif layout == "broadcast" and shape:
            t = t.expand(*shape)
        elif layout == "f":
            t = t.permute(*reversed(range(t.dim()))).contiguous().permute(*reversed(range(t.dim())))
        elif layout == "channels_last" and len(shape) == 3:
            t = t.permute(2, 0, 1)
        return t
    if layout == "transposed":
        arr = arr.T
    elif layout == "step" and shape:
        arr = arr[..., ::2]
    elif layout == "reversed" and shape:
        arr = arr[::-1]
    elif layout == "broadcast" and shape:
        arr = np.broadcast_to(arr, shape)
    elif layout == "f":
        arr = np.asfortranarray(arr)
    elif layout == "channels_last" and len(shape) == 3:
        arr = arr.transpose(2, 0, 1)
    if a["readonly"] and arr.flags.writeable:
        arr.flags.writeable = False
    return arr


class _Skip(Exception):
    """A spec whose arrays are too large, or that numpy / torch cannot build (not run, not counted)."""


#: What :func:`call` returns when the torch backend does not apply to a case.
NOT_APPLICABLE = object()


def build(spec: dict, backend: str):
    """``(args, kwargs)`` of a case, or :data:`NOT_APPLICABLE` for torch when the case has
    no array or an array torch cannot hold (strings, objects)."""

    def one(s: dict):
        if "array" in s:
            return build_array(s["array"], backend)
        return plain(s["value"])

    args = [one(s) for s in spec["args"]]
    kwargs = {k: one(s) for k, s in spec.get("kwargs", {}).items()}
    arrays = [x for x, s in zip(args, spec["args"]) if "array" in s]
    if backend == "torch" and (not arrays or any(x is None for x in arrays)):
        return NOT_APPLICABLE
    return args, kwargs


def call(spec: dict, backend: str):
    """Runs a case on one backend and returns the op's result (raising what the op raises)."""
    if spec["op"] == "_crash_probe":  # the harness's own check (tests/ops/test_fuzz.py)
        os.abort()
    from dgfusion import ops

    try:
        built = build(spec, backend)
    except _Skip:
        raise
    except Exception as exc:  # an input numpy or torch cannot make: not the op's doing
        raise _Skip from exc
    if built is NOT_APPLICABLE:
        return NOT_APPLICABLE
    args, kwargs = built
    op = spec["op"]
    if op == "set_num_threads":
        before = ops.get_num_threads()
        try:
            return ops.set_num_threads(*args, **kwargs)
        finally:
            ops.set_num_threads(before)
    if backend == "torch" and spec.get("grad"):
        import torch

        for i in (0, 3, 4):
            if isinstance(args[i], torch.Tensor) and args[i].is_floating_point():
                args[i] = args[i].detach().clone().requires_grad_(True)
        out = getattr(ops, op)(*args, **kwargs)
        out.sum().backward()
        return out
    return getattr(ops, op)(*args, **kwargs)


def outcome(spec: dict, backend: str) -> str | None:
    """``"ok"``, or the exception's type and first line; ``None`` when the backend does not apply."""
    try:
        result = call(spec, backend)
    except _Skip:
        raise
    except BaseException as exc:  # noqa: BLE001 - classifying every exception is the point
        message = str(exc).splitlines()[0][:300] if str(exc) else ""
        return f"{type(exc).__name__}: {message}"
    return None if result is NOT_APPLICABLE else "ok"


# --- worker --------------------------------------------------------------------------


def cap_memory(gigabytes: float) -> None:
    """Caps the address space at its current size plus ``gigabytes``."""
    with open("/proc/self/status") as f:
        vm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    limit = vm + int(gigabytes * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def worker(memory_gb: float) -> None:
    """Reads specs (one JSON line each) on stdin, writes ``[numpy, torch]`` outcomes."""
    import numpy as np  # noqa: F401 - imported before the cap
    import torch  # noqa: F401

    import dgfusion.ops  # noqa: F401

    cap_memory(memory_gb)
    out = sys.stdout
    for line in sys.stdin:
        spec = json.loads(line)
        try:
            result = [outcome(spec, "numpy"), None]
        except _Skip:
            result = "skip"
        else:
            try:
                result[1] = outcome(spec, "torch")
            except _Skip:
                pass  # torch cannot make these inputs (a dtype or a broadcast it lacks)
        out.write(json.dumps(result) + "\n")
        out.flush()


class Worker:
    """A child process running cases; restarted after each crash."""

    def __init__(self, memory_gb: float):
        self.memory_gb = memory_gb
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**os.environ, "PYTHONWARNINGS": "ignore"}
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", "--memory-gb", str(self.memory_gb)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
        )

    def run(self, spec: dict, timeout: float) -> tuple[str, Any]:
        """``("done", outcomes)``, ``("skip", None)`` or ``("crash", reason)``."""
        if self.proc is None or self.proc.poll() is not None:
            self.start()
        p = self.proc
        try:
            p.stdin.write(json.dumps(spec) + "\n")
            p.stdin.flush()
        except BrokenPipeError:
            return self.crashed(p)
        ready, _, _ = select.select([p.stdout], [], [], timeout)
        if not ready:
            p.kill()
            p.wait()
            self.proc = None
            return "crash", f"timeout after {timeout:.0f} s"
        line = p.stdout.readline()
        if not line:
            return self.crashed(p)
        result = json.loads(line)
        return ("skip", None) if result == "skip" else ("done", result)

    def crashed(self, p: subprocess.Popen) -> tuple[str, str]:
        code = p.wait()
        self.proc = None
        return "crash", (f"killed by signal {-code}" if code < 0 else f"exited with {code}")

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait()


def kind(result: str) -> str:
    """``ok``, ``clean`` (an exception of :data:`CLEAN`) or ``other``."""
    if result == "ok":
        return "ok"
    return "clean" if kind_name(result) in CLEAN else "other"


def kind_name(result: str) -> str:
    """The exception type of an outcome (``ok`` for none)."""
    return result.split(":")[0]


def save(out: Path, label: str, spec: dict, detail: Any) -> Path:
    text = json.dumps(spec, sort_keys=True)
    path = out / f"{label}-{spec['op']}-{hashlib.sha1(text.encode()).hexdigest()[:10]}.json"
    path.write_text(json.dumps({"detail": detail, "spec": spec, "replay": f"python scripts/fuzz.py --replay {path}"}, indent=1))
    return path


def fuzz(ops: list[str], seconds: float, seed: int, out: Path, memory_gb: float = 4.0, case_timeout: float = 60.0,
         max_cases: int | None = None, specs: list[dict] | None = None) -> dict:
    """Runs cases round-robin over ``ops`` for ``seconds`` (or the given ``specs``); returns the counts per op."""
    out.mkdir(parents=True, exist_ok=True)
    counts: dict[str, Counter] = defaultdict(Counter)
    seen_other: set[tuple[str, str]] = set()
    w = Worker(memory_gb)
    todo = iter(specs) if specs is not None else None
    deadline = time.monotonic() + seconds
    i = 0
    try:
        while time.monotonic() < deadline and (max_cases is None or i < max_cases):
            if todo is not None:
                spec = next(todo, None)
                if spec is None:
                    break
            else:
                spec = make_case(ops[i % len(ops)], seed * 10_000_000 + i // len(ops))
            i += 1
            status, result = w.run(spec, case_timeout)
            c = counts[spec["op"]]
            if status == "skip":
                continue
            c["cases"] += 1
            if status == "crash":
                c["crashes"] += 1
                print(f"CRASH {spec['op']}: {result} -> {save(out, 'crash', spec, result)}", flush=True)
                continue
            numpy_result, torch_result = result
            for r in (numpy_result, torch_result):
                if r is not None:
                    c[kind(r)] += 1
                    if kind(r) == "other" and (spec["op"], r[:60]) not in seen_other:
                        seen_other.add((spec["op"], r[:60]))
                        print(f"OTHER {spec['op']}: {r} -> {save(out, 'other', spec, r)}", flush=True)
            if torch_result is not None:
                c["torch_runs"] += 1
                if kind_name(numpy_result) != kind_name(torch_result):
                    c["mismatches"] += 1
                    if c["mismatches"] <= 5:
                        print(f"MISMATCH {spec['op']}: {result} -> {save(out, 'mismatch', spec, result)}", flush=True)
    except KeyboardInterrupt:  # Ctrl-C ends a long run early; the counts so far are kept
        print("interrupted", flush=True)
    finally:
        w.close()
    summary = {op: dict(counts[op]) for op in sorted(counts)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def table(summary: dict) -> str:
    cols = ["cases", "ok", "clean", "other", "crashes", "torch_runs", "mismatches"]
    lines = [f"{'op':<24}" + "".join(f"{c:>11}" for c in cols)]
    for op, c in summary.items():
        lines.append(f"{op:<24}" + "".join(f"{c.get(k, 0):>11}" for k in cols))
    total = Counter()
    for c in summary.values():
        total.update(c)
    lines.append(f"{'total':<24}" + "".join(f"{total.get(k, 0):>11}" for k in cols))
    return "\n".join(lines)


def replay(path: Path) -> None:
    """Runs a saved case here, numpy then torch, printing each outcome (a crash shows itself)."""
    spec = json.loads(path.read_text())["spec"]
    print(json.dumps(spec))
    for backend in ("numpy", "torch"):
        print(backend, "->", outcome(spec, backend), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ops", default=",".join(CASES), help="comma-separated op names (default: all)")
    p.add_argument("--out", type=Path, default=Path("fuzz_out"))
    p.add_argument("--memory-gb", type=float, default=4.0, help="address space a worker may add after its imports")
    p.add_argument("--case-timeout", type=float, default=60.0)
    p.add_argument("--replay", type=Path)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        worker(a.memory_gb)
        return 0
    if a.replay:
        replay(a.replay)
        return 0
    ops = [o for o in a.ops.split(",") if o]
    unknown = sorted(set(ops) - set(CASES))
    if unknown:
        p.error(f"unknown ops {unknown}; choose from {sorted(CASES)}")
    summary = fuzz(ops, a.minutes * 60, a.seed, a.out, a.memory_gb, a.case_timeout)
    print(table(summary))
    bad = sum(c.get("crashes", 0) + c.get("other", 0) + c.get("mismatches", 0) for c in summary.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
