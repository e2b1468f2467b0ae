"""What a benchmark ran on: the CPU model and the SIMD path each Rust kernel took.

The path comes from the Rust core itself (``dgfusion.ops.simd_kernels``: the path each
dispatched kernel last ran), so a table states what ran, not what was meant to run.
``DGFUSION_SIMD=generic|avx2|avx512`` picks the path for the whole process; running a
benchmark once per path measures them all on one machine.
"""

from __future__ import annotations

import os
import platform

from dgfusion import ops

ONE_PATH = "baseline (one path)"
"""The ``simd`` cell of an op whose kernels are written once, for the baseline."""


def cpu_model() -> str:
    """The CPU's model name (from ``/proc/cpuinfo`` on Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "Model", "Hardware")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def header() -> str:
    """One line: CPU, the path the kernels take, what asked for it, the paths available, and
    the OpenMP wait policy torch's threads run with (see :func:`spin_note`)."""
    asked = os.environ.get("DGFUSION_SIMD", "").strip() or "unset: the best one"
    return (f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs); SIMD path: {ops.simd_path()} "
            f"(DGFUSION_SIMD {asked}; this CPU runs {', '.join(ops.simd_paths())}); "
            f"OMP_WAIT_POLICY {omp_wait_policy()}")


def omp_wait_policy() -> str:
    """``OMP_WAIT_POLICY`` as torch's OpenMP runtime read it at start-up, or ``unset``."""
    return os.environ.get("OMP_WAIT_POLICY", "").strip() or "unset"


def spin_note(threads: list[int]) -> str | None:
    """A line for tables with rows of more than one thread, unless OpenMP threads sleep when idle.

    After a torch peer's call, libgomp's threads keep spinning for a few milliseconds by
    default, on the cores our next call's threads need: on the 2-core VM a 2-thread IoU call
    right after a torch convolution took as long as a 1-thread one. Rows measured that way
    understate what more threads give.
    """
    policy = omp_wait_policy()
    if max(threads, default=1) <= 1 or policy.lower() == "passive":
        return None
    return (f"Rows of more than one thread ran with OMP_WAIT_POLICY {policy}: torch's OpenMP threads "
            "spin for a few ms after each torch peer's call, on the cores ours need, so those rows understate our "
            "threads. OMP_WAIT_POLICY=PASSIVE measures them without that.")


def path_of(*modules: str) -> str:
    """The path(s) the kernels of these Rust modules (``voxel``, ``matching``, ``peaks``)
    last ran, or :data:`ONE_PATH` when none of them is dispatched."""
    taken = {p for k, p in ops.simd_kernels().items() if k.split(".")[0] in modules and p is not None}
    return "/".join(sorted(taken)) if taken else ONE_PATH
