"""The SIMD path of the Rust kernels: reported from Rust, chosen by ``DGFUSION_SIMD``,
and the same results on every path this CPU has (each path runs in a fresh process,
as the path is fixed when the core loads)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dgfusion import _core, ops

# Voxelises a sweep and matches 60 x 60 instances with integer features (exact dot
# products, so fused and unfused multiply-adds agree), then prints what ran.
PROBE = """
import json, numpy as np
from dgfusion import ops
rng = np.random.default_rng(0)
pts = rng.uniform(-3, 3, (20001, 4)).astype(np.float32)
v, c, n = ops.voxelize(pts, (0.1, 0.1, 0.2), (-2, -2, -1, 2, 2, 1), 4, 3000)
d = ops.dynamic_voxelize(pts, (0.1, 0.1, 0.2), (-2, -2, -1, 2, 2, 1))
boxes = np.zeros((60, 7), np.float32)
boxes[:, 0] = np.arange(60) * 3.0
boxes[:, 3:6] = 2.0
cam = boxes.copy()
cam[::2, 0] += 0.1
cam[1::2, 0] += 1.5
feat = lambda: rng.integers(-4, 5, (60, 300)).astype(np.float32)
m = ops.match_instances(boxes, cam, feat(), feat(), np.zeros(60, int), np.zeros(60, int), grouping="none")
ramp = np.add.outer(np.arange(40.0), np.arange(40.0)).astype(np.float32)  # few peaks: window maxima
heat = np.stack([ramp, ramp[::-1] + rng.integers(0, 2, (40, 40))]).astype(np.float32)
p = ops.heatmap_peaks(heat, kernel=3, k=30, groups=[2])
digest = [float(v.sum()), c.tolist()[:50], n.tolist()[:50], d.tolist()[:300], m.eip.tolist(), m.c_hip.tolist(),
          m.l_hip.tolist(), m.c_hip_similarity.tolist(), m.l_hip_similarity.tolist(), p.cells.tolist(), p.logits.tolist()]
print(json.dumps({"path": ops.simd_path(), "kernels": ops.simd_kernels(), "digest": digest}))
"""

# Kernels whose widest build is narrower than AVX-512 (the cell keys measured slower there).
CAPPED = {"voxel.cell_keys": "avx2"}
ORDER = ["generic", "avx2", "avx512"]


def expected_path(kernel: str, path: str) -> str:
    """The path ``kernel`` runs when ``path`` is asked for."""
    cap = CAPPED.get(kernel, "avx512")
    return min(path, cap, key=ORDER.index)


def run_probe(simd: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "DGFUSION_SIMD"}
    if simd is not None:
        env["DGFUSION_SIMD"] = simd
    return subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env)


def test_paths_are_reported_from_the_core():
    paths = ops.simd_paths()
    assert paths[0] == "generic" and set(paths) <= {"generic", "avx2", "avx512"}
    assert ops.simd_path() in paths
    ops.voxelize(np.zeros((4, 4), np.float32), (1, 1, 1), (0, 0, 0, 2, 2, 2), 2, 4)
    kernels = ops.simd_kernels()
    assert {"voxel.cell_keys", "voxel.assign", "matching.similarity", "peaks.window_max"} <= set(kernels)
    assert kernels["voxel.assign"] == ops.simd_path()
    assert kernels["voxel.cell_keys"] == expected_path("voxel.cell_keys", ops.simd_path())


def test_every_path_gives_the_results_of_the_generic_one():
    runs = {}
    for path in ops.simd_paths():
        proc = run_probe(path)
        assert proc.returncode == 0, proc.stderr
        runs[path] = json.loads(proc.stdout)
        assert runs[path]["path"] == path
        # Every kernel of the probe ran, on the path asked for (or its cap).
        kernels = runs[path]["kernels"]
        assert all(p is not None for p in kernels.values()), kernels
        assert kernels == {k: expected_path(k, path) for k in kernels}
    generic = runs["generic"]["digest"]
    assert len(generic[4]) > 0 and len(generic[5]) > 0, "the probe must produce easy and hard pairs"
    for path, run in runs.items():
        assert run["digest"] == generic, path
    # Unset: the best path this CPU has.
    best = run_probe(None)
    assert json.loads(best.stdout)["path"] == ops.simd_paths()[-1]


@pytest.mark.parametrize("value", ["sse9", "avx512"])
def test_an_unknown_or_unavailable_path_fails_the_import_by_name(value):
    if value in ops.simd_paths():
        pytest.skip(f"this CPU runs {value}")
    # The compiled core alone (the package would import torch first: seconds per run).
    load = (f"import importlib.util as u; s = u.spec_from_file_location('dgfusion._core', {_core.__file__!r}); "
            "s.loader.exec_module(u.module_from_spec(s))")
    proc = subprocess.run([sys.executable, "-c", load], capture_output=True, text=True,
                          env={**os.environ, "DGFUSION_SIMD": value})
    assert proc.returncode != 0
    assert "ValueError: DGFUSION_SIMD:" in proc.stderr and value in proc.stderr
    proc = subprocess.run([sys.executable, "-c", load], capture_output=True, text=True, env={**os.environ, "DGFUSION_SIMD": "generic"})
    assert proc.returncode == 0, proc.stderr
