"""Instance ops vs their peers, measured in one run: DIPM matching and the IGPE scatter.

Goals (issue "DGFusion"):

- DIPM on 200 LiDAR x 200 camera proposals with 256-wide features (rotated BEV IoU
  included) on one core under 0.2 ms with AVX-512 (the paper's GPU figure), 0.3 ms with
  AVX2 + FMA, and at most 3x that on the generic path. Peer: the same
  matching in torch with a vectorised torch rotated IoU (polygon clipping by
  edge intersections and contained corners, angle sort, shoelace).
- The four-neighbour scatter of 100,000 features of width 80 into an 80 x 180 x 180
  map at least 3x faster than a numba loop and 8x faster than torch ``index_add_``.

Every peer's output is checked against ours before it is timed. ``*_ms`` are medians
of the wall time of repeated calls after a warm-up; ``*_cpu_ms`` the least process CPU
time of a call (robust to other processes preempting this one on a shared machine;
with one thread it is the work itself). Ratios are peer time / our time; ``met`` uses
the CPU ratio on one-thread rows and the wall ratio otherwise.

The table starts with the CPU model and the SIMD path of the Rust kernels; each row
names the path its op's kernels took (``simd``); ``DGFUSION_SIMD=generic|avx2|avx512``
picks it.

Run: ``python benchmarks/bench_instance.py [--quick] [--threads 1,2]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from dgfusion import ops
from machine import header, path_of, spin_note

DIPM_GOAL_MS = {"avx512": 0.2, "avx2": 0.3, "generic": 0.9}
SCATTER_GOALS = {"numba loop": 3.0, "torch index_add_": 8.0}


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """``(median wall time, least process CPU time)`` of ``fn()`` in milliseconds."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return statistics.median(wall), min(cpu)


# --- DIPM ---------------------------------------------------------------------------------


def dipm_scene(n: int, width: int, extent: float, seed: int) -> dict[str, np.ndarray]:
    """``n`` LiDAR and ``n`` camera proposals: 3/4 of the camera ones jitter a LiDAR one
    (centre sigma 0.15 m, sizes +-10 %, yaw sigma 0.05 rad), the rest are elsewhere."""
    rng = np.random.default_rng(seed)
    sizes = rng.uniform([0.5, 0.5], [10.0, 3.0], size=(n, 2))
    lidar = np.zeros((n, 9), np.float32)
    lidar[:, 0:2] = rng.uniform(-extent, extent, size=(n, 2))
    lidar[:, 2] = rng.uniform(-1.0, 1.0, n)
    lidar[:, 3:5] = sizes
    lidar[:, 5] = 1.6
    lidar[:, 6] = rng.uniform(-math.pi, math.pi, n)
    source = rng.permutation(n)
    camera = lidar[source].copy()
    paired = int(0.75 * n)
    camera[:paired, 0:2] += rng.normal(0.0, 0.15, size=(paired, 2))
    camera[:paired, 3:5] *= rng.uniform(0.9, 1.1, size=(paired, 2))
    camera[:paired, 6] += rng.normal(0.0, 0.05, paired)
    camera[paired:, 0:2] = rng.uniform(-extent, extent, size=(n - paired, 2))
    lidar_labels = rng.integers(0, 10, n)
    # The camera head mostly agrees with the LiDAR head on the class of a shared object.
    camera_labels = np.where(rng.uniform(size=n) < 0.9, lidar_labels[source], rng.integers(0, 10, n))
    return {
        "lidar_boxes": lidar,
        "camera_boxes": camera.astype(np.float32),
        "lidar_features": rng.normal(size=(n, width)).astype(np.float32),
        "camera_features": rng.normal(size=(n, width)).astype(np.float32),
        "lidar_labels": lidar_labels,
        "camera_labels": camera_labels,
    }


def _corners(boxes: torch.Tensor) -> torch.Tensor:
    """``(N, 4, 2)`` counter-clockwise BEV corners."""
    x, y, dx, dy, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    u = torch.tensor([-0.5, 0.5, 0.5, -0.5], dtype=boxes.dtype)
    v = torch.tensor([-0.5, -0.5, 0.5, 0.5], dtype=boxes.dtype)
    lu, lv = dx[:, None] * u, dy[:, None] * v
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    return torch.stack((x[:, None] + lu * c - lv * s, y[:, None] + lu * s + lv * c), dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def torch_iou_bev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Vectorised rotated BEV IoU ``(N, M)`` in torch (the peer's IoU)."""
    n, m = a.shape[0], b.shape[0]
    pa = _corners(a)[:, None].expand(n, m, 4, 2)
    pb = _corners(b)[None].expand(n, m, 4, 2)
    ea, eb = pa.roll(-1, dims=2) - pa, pb.roll(-1, dims=2) - pb
    # Edge i of A against edge j of B: pa_i + t ea_i = pb_j + u eb_j.
    r, s = ea[:, :, :, None], eb[:, :, None]
    qp = pb[:, :, None] - pa[:, :, :, None]
    den = _cross(r, s)
    safe = torch.where(den.abs() > 1e-12, den, torch.ones_like(den))
    t, u = _cross(qp, s) / safe, _cross(qp, r) / safe
    hit = (den.abs() > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    points = (pa[:, :, :, None] + t[..., None] * r).reshape(n, m, 16, 2)
    # Corners inside the other (counter-clockwise) rectangle.
    a_in_b = (_cross(eb[:, :, None], pa[:, :, :, None] - pb[:, :, None]) >= 0).all(dim=3)
    b_in_a = (_cross(ea[:, :, None], pb[:, :, :, None] - pa[:, :, None]) >= 0).all(dim=3)
    verts = torch.cat((pa, pb, points), dim=2)
    mask = torch.cat((a_in_b, b_in_a, hit.reshape(n, m, 16)), dim=2)
    count = mask.sum(dim=2)
    centre = (verts * mask[..., None]).sum(dim=2) / count.clamp(min=1)[..., None]
    rel = verts - centre[:, :, None]
    angle = torch.where(mask, torch.atan2(rel[..., 1], rel[..., 0]), torch.full_like(rel[..., 0], 10.0))
    order = angle.argsort(dim=2)
    sv = torch.gather(verts, 2, order[..., None].expand(n, m, 24, 2))
    sm = torch.gather(mask, 2, order)
    sv = torch.where(sm[..., None], sv, sv[:, :, :1])
    inter = 0.5 * _cross(sv, sv.roll(-1, dims=2)).sum(dim=2).abs()
    inter = torch.where(count >= 3, inter, torch.zeros_like(inter))
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    union = area_a[:, None] + area_b[None] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


GROUPS = {"collision": [0, 0, 0, 0, 0, 1, 0, 0, 1, 1], "cbgs": [0, 1, 1, 2, 2, 3, 4, 4, 5, 5], "none": [0] * 10}


def torch_match(s: dict[str, torch.Tensor], iou_threshold: float = 0.7, grouping: str = "cbgs") -> tuple[torch.Tensor, ...]:
    """The same DIPM matching in torch: ``(eip, c_hip, l_hip)``."""
    groups = torch.tensor(GROUPS[grouping])
    lb, cb, lf, cf = s["lidar_boxes"], s["camera_boxes"], s["lidar_features"], s["camera_features"]
    lg, cg = groups[s["lidar_labels"]], groups[s["camera_labels"]]
    n, m = lb.shape[0], cb.shape[0]
    best, j = torch_iou_bev(lb, cb).max(dim=1)  # first maximum on ties
    i = torch.nonzero(best >= iou_threshold).squeeze(1)
    j, best = j[i], best[i]
    col_best = torch.full((m,), -1.0).scatter_reduce(0, j, best, "amax")
    top = best == col_best[j]
    i, j = i[top], j[top]
    owner = torch.full((m,), n).scatter_reduce(0, j, i, "amin")
    won = i == owner[j]
    i, j = i[won], j[won]
    same = lg[i] == cg[j]
    eip = torch.stack((i[same], j[same]), dim=1)
    eip = eip[eip[:, 0].argsort()]
    if eip.shape[0] == 0:
        empty = torch.zeros((0, 2), dtype=torch.long)
        return eip, empty, empty
    cam_free = torch.ones(m, dtype=torch.bool)
    cam_free[eip[:, 1]] = False
    lid_free = torch.ones(n, dtype=torch.bool)
    lid_free[eip[:, 0]] = False
    k = torch.nonzero(cam_free).squeeze(1)
    partner = eip[(cf[k] @ cf[eip[:, 1]].t()).argmax(dim=1), 0]
    c_hip = torch.stack((k, partner), dim=1)[cg[k] == lg[partner]]
    q = torch.nonzero(lid_free).squeeze(1)
    partner = eip[(lf[q] @ lf[eip[:, 0]].t()).argmax(dim=1), 1]
    l_hip = torch.stack((q, partner), dim=1)[lg[q] == cg[partner]]
    return eip, c_hip, l_hip


def bench_dipm(repeats: int, threads: int) -> list[dict]:
    rows = []
    for scene, extent in (("spread (+-54 m)", 54.0), ("crowded (+-25 m)", 25.0)):
        s = dipm_scene(200, 256, extent, seed=0)
        st = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in s.items()}
        ours = ops.match_instances(**s, iou_threshold=0.7, grouping="cbgs")
        peer = torch_match(st)
        agree = all(
            np.array_equal(a, b.numpy()) for a, b in zip((ours.eip, ours.c_hip, ours.l_hip), peer)
        )
        t_ours, c_ours = timed(lambda: ops.match_instances(**s, iou_threshold=0.7, grouping="cbgs"), repeats * 20)
        t_iou, _ = timed(lambda: ops.boxes_iou_bev(s["lidar_boxes"], s["camera_boxes"]), repeats * 20)
        t_peer, c_peer = timed(lambda: torch_match(st), repeats)
        simd = path_of("matching")
        goal = DIPM_GOAL_MS[ops.simd_path()]
        rows.append({
            "benchmark": f"DIPM 200x200x256, {scene}",
            "threads": threads,
            "simd": simd,
            "N_E": len(ours.eip),
            "C-HIP": len(ours.c_hip),
            "L-HIP": len(ours.l_hip),
            "ours_ms": t_ours,
            "ours_cpu_ms": c_ours,
            "dense_iou_matrix_ms": t_iou,
            "peer": "torch (vectorised rotated IoU)",
            "peer_ms": t_peer,
            "ratio": t_peer / t_ours,
            "goal": f"< {goal} ms",
            "met": (c_ours if threads == 1 else t_ours) < goal,
            "agree": agree,
        })
    return rows


# --- four-neighbour scatter ------------------------------------------------------------------


def scatter_inputs(k: int, c: int, h: int, w: int, seed: int) -> dict[str, np.ndarray]:
    """``k`` features spread over the map and one cell beyond it on every side."""
    rng = np.random.default_rng(seed)
    return {
        "bev": rng.normal(size=(c, h, w)).astype(np.float32),
        "rows": rng.uniform(-1.0, h + 1.0, k),
        "cols": rng.uniform(-1.0, w + 1.0, k),
        "features": rng.normal(size=(k, c)).astype(np.float32),
        "weights": rng.uniform(0.0, 1.0, k).astype(np.float32),
    }


def numba_scatter_fn():
    """The numba loop peer (compiled on first call), or ``None`` without numba."""
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False)
    def scatter(bev, rows, cols, features, weights):
        out = bev.copy()
        c, h, w = bev.shape
        for k in range(rows.shape[0]):
            r0 = int(math.floor(rows[k]))
            c0 = int(math.floor(cols[k]))
            for dc in range(2):
                for dr in range(2):
                    r, cc = r0 + dr, c0 + dc
                    if 0 <= r < h and 0 <= cc < w:
                        for ch in range(c):
                            out[ch, r, cc] += weights[k] * features[k, ch]
        return out

    return scatter


def torch_cells(rows: torch.Tensor, cols: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(feature index, linear cell)`` of every valid neighbour, in torch."""
    r0, c0 = rows.floor().long(), cols.floor().long()
    r = torch.stack((r0, r0 + 1, r0, r0 + 1), dim=1)
    c = torch.stack((c0, c0, c0 + 1, c0 + 1), dim=1)
    valid = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    k = torch.arange(rows.shape[0])[:, None].expand_as(r)[valid]
    return k, (r * w + c)[valid]


def torch_scatter_chw(bev, rows, cols, features, weights):
    """torch peer: ``index_add_`` along the cells of the ``(C, H*W)`` map."""
    c, h, w = bev.shape
    k, cells = torch_cells(rows, cols, h, w)
    out = bev.clone().reshape(c, h * w)
    out.index_add_(1, cells, (weights[:, None] * features)[k].t())
    return out.reshape(c, h, w)


def torch_scatter_hwc(bev, rows, cols, features, weights):
    """torch peer: ``index_add_`` along rows of a cell-major ``(H*W, C)`` copy."""
    c, h, w = bev.shape
    k, cells = torch_cells(rows, cols, h, w)
    out = bev.permute(1, 2, 0).reshape(h * w, c).clone()
    out.index_add_(0, cells, (weights[:, None] * features)[k])
    return out.t().reshape(c, h, w).contiguous()


def bench_scatter(repeats: int, threads: int, k: int = 100_000, c: int = 80, h: int = 180, w: int = 180) -> list[dict]:
    s = scatter_inputs(k, c, h, w, seed=0)
    st = {name: torch.from_numpy(v) for name, v in s.items()}
    ours = ops.four_neighbour_scatter(**s)
    t_ours, c_ours = timed(lambda: ops.four_neighbour_scatter(**s), repeats)
    peers: list[tuple[str, str, Callable[[], np.ndarray]]] = []
    numba_fn = numba_scatter_fn()
    if numba_fn is not None:
        peers.append(("numba loop", "numba loop (C, H, W)", lambda: numba_fn(s["bev"], s["rows"], s["cols"], s["features"], s["weights"])))
    peers.append(("torch index_add_", "torch index_add_ on (C, H*W)", lambda: torch_scatter_chw(**st).numpy()))
    peers.append(("torch index_add_", "torch index_add_ on (H*W, C)", lambda: torch_scatter_hwc(**st).numpy()))
    rows = []
    for kind, name, fn in peers:
        agree = bool(np.allclose(fn(), ours, rtol=1e-4, atol=1e-4))
        t_peer, c_peer = timed(fn, repeats)
        goal = SCATTER_GOALS[kind]
        ratio, cpu_ratio = t_peer / t_ours, c_peer / c_ours
        rows.append({
            "benchmark": f"scatter {k} x {c} into {h}x{w}",
            "threads": threads,
            "simd": path_of("scatter"),
            "ours_ms": t_ours,
            "ours_cpu_ms": c_ours,
            "peer": name,
            "peer_ms": t_peer,
            "peer_cpu_ms": c_peer,
            "ratio": ratio,
            "cpu_ratio": cpu_ratio,
            "goal": f">= {goal:g}x",
            "met": (cpu_ratio if threads == 1 else ratio) >= goal,
            "agree": agree,
        })
    # Forward + backward through the torch op (no goal; one row so a regression shows).
    g = torch.ones(c, h, w)
    t_fb, c_fb = timed(lambda: torch_backward(st, g), repeats)
    rows.append({
        "benchmark": f"scatter forward+backward (torch op) {k} x {c} into {h}x{w}",
        "threads": threads,
        "simd": path_of("scatter"),
        "ours_ms": t_fb,
        "ours_cpu_ms": c_fb,
        "peer": "-",
    })
    return rows


def torch_backward(st: dict[str, torch.Tensor], grad: torch.Tensor) -> None:
    f = st["features"].clone().requires_grad_(True)
    w = st["weights"].clone().requires_grad_(True)
    out = ops.four_neighbour_scatter(st["bev"], st["rows"], st["cols"], f, w)
    out.backward(grad)


def print_table(rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        cells = [f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        print("| " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> list[dict]:
    """Prints the tables; returns their rows (DIPM first, then the scatter)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--threads", default=f"1,{ops.get_num_threads()}", help="comma-separated thread counts")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else 10
    counts = sorted({int(t) for t in args.threads.split(",") if t.strip()})
    before = (ops.get_num_threads(), torch.get_num_threads())
    rows: list[dict] = []
    try:
        for n in counts:
            ops.set_num_threads(n)
            torch.set_num_threads(n)
            rows += bench_dipm(repeats, n)
        for n in counts:
            ops.set_num_threads(n)
            torch.set_num_threads(n)
            rows += bench_scatter(repeats, n)
    finally:
        ops.set_num_threads(before[0])
        torch.set_num_threads(before[1])
    print("\n## Instance ops (ratio = peer time / our time)\n")
    print(header() + "\n")
    print_table(rows)
    if note := spin_note(counts):
        print("\n" + note)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
