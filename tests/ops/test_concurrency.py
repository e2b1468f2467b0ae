"""Ops called from 8 Python threads at once (they release the GIL, and output buffers
are recycled between calls) give the results of the same calls one after another."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from dgfusion import ops

THREADS = 8
ROUNDS = 3
RANGE = [-8.0, -8.0, -2.0, 8.0, 8.0, 2.0]


def boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    b = np.zeros((n, 7), np.float32)
    b[:, :3] = rng.uniform(-6, 6, (n, 3))
    b[:, 3:6] = rng.uniform(0.5, 3, (n, 3))
    b[:, 6] = rng.uniform(-3, 3, n)
    return b


def workload(seed: int) -> dict:
    """One thread's calls: each op on inputs of its own, large enough that the voxel and
    scatter outputs (over 4 MB) go through the recycled-buffer pool."""
    rng = np.random.default_rng(seed)
    xy, z = rng.uniform(-8, 8, (6000, 2)), rng.uniform(-2, 2, (6000, 1))
    points = np.concatenate([xy, z, rng.normal(size=(6000, 1))], 1).astype(np.float32)
    bev = rng.normal(size=(64, 128, 128)).astype(np.float32)
    k = 400
    rows, cols = rng.uniform(-1, 129, k), rng.uniform(-1, 129, k)
    b_l, b_c = boxes(rng, 40), boxes(rng, 30)
    b_c[:20] = b_l[:20] + rng.normal(0, 0.1, (20, 7)).astype(np.float32)  # some EIPs
    f_l, f_c = rng.normal(size=(40, 32)).astype(np.float32), rng.normal(size=(30, 16)).astype(np.float32)
    lab_l, lab_c = rng.integers(0, 10, 40), rng.integers(0, 10, 30)
    heat = rng.normal(size=(2, 6, 64, 64)).astype(np.float32)
    scores = rng.uniform(size=40).astype(np.float32)
    calls = {
        "voxelize": lambda: ops.voxelize(points, [0.25, 0.25, 4.0], RANGE, 100, 20_000),
        "dynamic_voxelize": lambda: ops.dynamic_voxelize(points, [0.25, 0.25, 4.0], RANGE),
        "four_neighbour_scatter": lambda: ops.four_neighbour_scatter(bev, rows, cols, rng_free(bev, k, seed), np.ones(k, np.float32)),
        "scatter_backward": lambda: scatter_grads(bev, rows, cols, k, seed),
        "bilinear_sample": lambda: ops.bilinear_sample(bev, rows, cols),
        "boxes_iou_bev": lambda: ops.boxes_iou_bev(b_l, b_c),
        "boxes_iou_3d": lambda: ops.boxes_iou_3d(b_l, b_c),
        "nms_bev": lambda: ops.nms_bev(b_l, scores, 0.2),
        "circle_nms": lambda: ops.circle_nms(b_l[:, :2], scores, 1.0),
        "heatmap_peaks": lambda: ops.heatmap_peaks(heat, 3, 50, groups=[1, 2, 3]),
        "match_instances": lambda: ops.match_instances(b_l, b_c, f_l, f_c, lab_l, lab_c, 0.3, "none"),
    }
    return calls


def rng_free(bev: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Features that depend only on the seed (computed afresh by every call)."""
    return np.random.default_rng(seed + 1).normal(size=(k, bev.shape[0])).astype(np.float32)


def scatter_grads(bev: np.ndarray, rows, cols, k: int, seed: int):
    f = torch.from_numpy(rng_free(bev, k, seed)).requires_grad_(True)
    w = torch.ones(k, requires_grad=True)
    out = ops.four_neighbour_scatter(torch.from_numpy(bev), torch.from_numpy(rows), torch.from_numpy(cols), f, w)
    (out * out).sum().backward()
    return f.grad.numpy(), w.grad.numpy()


def flatten(result) -> list[np.ndarray]:
    """The arrays of an op's result (a tuple, a dataclass or one array)."""
    if isinstance(result, (tuple, list)):
        return [a for r in result for a in flatten(r)]
    if hasattr(result, "__dataclass_fields__"):
        return [a for f in result.__dataclass_fields__ for a in flatten(getattr(result, f))]
    return [np.asarray(result.detach() if isinstance(result, torch.Tensor) else result)]


def run_all(calls: dict) -> dict:
    return {name: [a.copy() for a in flatten(call())] for name, call in calls.items()}


def test_eight_threads_at_once_give_the_serial_results():
    loads = [workload(seed) for seed in range(THREADS)]
    serial = [run_all(calls) for calls in loads]

    def thread(i: int) -> list[dict]:
        # Several rounds, outputs dropped between them: buffers freed by one thread are
        # recycled into another's outputs while it still computes.
        return [run_all(loads[i]) for _ in range(ROUNDS)]

    with ThreadPoolExecutor(THREADS) as pool:
        concurrent = list(pool.map(thread, range(THREADS)))
    for i in range(THREADS):
        for round_result in concurrent[i]:
            for name, arrays in serial[i].items():
                got = round_result[name]
                assert len(got) == len(arrays), name
                for a, b in zip(arrays, got):
                    np.testing.assert_array_equal(a, b, err_msg=f"thread {i}, {name}")
    # Different threads had different inputs (a shared result would not show above).
    assert not np.array_equal(serial[0]["voxelize"][0][:10], serial[1]["voxelize"][0][:10])


def test_bilinear_sample_releases_the_gil():
    rng = np.random.default_rng(0)
    bev = rng.normal(size=(32, 256, 256)).astype(np.float32)
    rows, cols = rng.uniform(0, 256, 100_000), rng.uniform(0, 256, 100_000)
    windows = []

    def sample() -> None:
        for _ in range(2):
            start = time.perf_counter()
            ops.bilinear_sample(bev, rows, cols)
            windows.append((start, time.perf_counter()))

    worker = threading.Thread(target=sample)
    ticks = []
    worker.start()
    while worker.is_alive():  # Python work on this thread: it runs only without the GIL held
        ticks.append(time.perf_counter())
    worker.join()
    ticks = np.array(ticks)
    for start, end in windows:
        margin = (end - start) / 5
        assert ((ticks > start + margin) & (ticks < end - margin)).any(), f"no Python ran during a {end - start:.3f} s call"
