"""Geometry ops vs their peers, measured in one run: voxelisation, rotated IoU, NMS.

Targets (issue "Foundation", one thread on the 2-core development machine):

- voxels (300,000 LiDAR-like points in [-54, -54, -5, 54, 54, 3], voxel
  0.075 x 0.075 x 0.2, 10 points, 120,000 voxels): >= 4x faster than spconv
  ``PointToVoxel`` (CPU); pillars (0.2 x 0.2 x 8, 32 points, 30,000 voxels): >= 3x;
- IoU 1000 x 1000 detection-like boxes: >= 25x faster than shapely STRtree;
- rotated NMS on 1000 boxes: < 5 ms;
- LiDAR depth images (``points_to_depth_maps``, 6 cameras of 256 x 704): against the
  torch ``scatter_reduce`` version (no goal).

Peers: spconv ``PointToVoxel``, a torch-native voxeliser (``torch.unique``), a numba
loop with a reused dense grid (SECOND-style), shapely 2 (vectorised, STRtree), numba
circle NMS (CenterPoint's). Every peer's output is checked against ours before it is
timed. Times are medians over interleaved repeats (ours and the peer alternate, so
load on a shared machine hits both), as wall time and as process CPU time (robust
when other processes preempt ours; all threads summed); ratio = peer / ours.

Every table starts with the CPU model and the SIMD path of the Rust kernels; each row
names the path its op's kernels took (``simd``). ``DGFUSION_SIMD=generic|avx2|avx512``
picks the path, so one machine measures each.

Run: ``python benchmarks/bench_ops.py [--quick] [--threads 1,2]``; ``main(argv)`` returns the rows.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import shapely
import torch

from dgfusion import ops
from machine import header, path_of, spin_note

RANGE = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
VOXELS = dict(voxel_size=(0.075, 0.075, 0.2), max_points=10, max_voxels=120_000)
PILLARS = dict(voxel_size=(0.2, 0.2, 8.0), max_points=32, max_voxels=30_000)
GOALS = {"voxels": 4.0, "pillars": 3.0, "iou 1000": 25.0}
NMS_GOAL_MS = 5.0


def interleaved(fns: list[Callable[[], object]], repeats: int, warmup: int = 1) -> list[tuple[float, float]]:
    """Median wall and process-CPU times (ms) of several functions, run alternately.

    CPU time (all threads of the process) is robust to a loaded machine, where other
    processes preempt ours; for one-thread runs it is the time an idle machine shows.
    """
    for fn in fns:
        for _ in range(warmup):
            fn()
    wall: list[list[float]] = [[] for _ in fns]
    cpu: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, w, c in zip(fns, wall, cpu):
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            w.append((time.perf_counter() - w0) * 1e3)
            c.append((time.process_time() - c0) * 1e3)
    return [(statistics.median(w), statistics.median(c)) for w, c in zip(wall, cpu)]


# --- workloads ----------------------------------------------------------------------------


def lidar_sweeps(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 5)`` float32 ``x y z intensity dt``: 32-beam spinning-LiDAR sweeps (nuScenes-like
    elevations, 1.84 m mounting height) of a scene with a ground plane and obstacles at
    azimuth-dependent distances, in firing order, 10 sweeps of an ego moving 0.5 m a sweep."""
    rng = np.random.default_rng(seed)
    elevation = np.deg2rad(np.linspace(-30.67, 10.67, 32))
    per_sweep = -(-n // 10)
    steps = int(per_sweep / 32 / 0.85) + 1
    azimuth = np.linspace(-np.pi, np.pi, steps, endpoint=False)
    sectors = rng.uniform(4.0, 70.0, 90)
    sweeps = []
    for s in range(10):
        az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # azimuth-major firing order
        az, el = az.ravel(), el.ravel()
        wall = sectors[((az + np.pi) / (2 * np.pi) * len(sectors)).astype(int) % len(sectors)]
        ground = np.where(el < 0, 1.84 / np.tan(-np.minimum(el, -1e-3)), np.inf)
        r = np.minimum(ground, wall / np.cos(el)) + rng.normal(0, 0.02, az.shape)
        keep = rng.uniform(size=az.shape) < 0.9  # dropped returns
        r, az, el = r[keep], az[keep], el[keep]
        pts = np.stack([r * np.cos(el) * np.cos(az) - 0.5 * s, r * np.cos(el) * np.sin(az), r * np.sin(el),
                        rng.uniform(0, 255, r.shape), np.full(r.shape, 0.05 * s)], axis=1)
        sweeps.append(pts)
    return np.concatenate(sweeps)[:n].astype(np.float32)


def detection_boxes(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 9)`` detection-like boxes: jittered copies around ``n / 10`` objects."""
    rng = np.random.default_rng(seed)
    k = max(n // 10, 1)
    objects = np.concatenate([rng.uniform(-50, 50, (k, 2)), rng.uniform(-2, 1, (k, 1)),
                              rng.uniform([0.5, 0.5, 1.0], [12, 3, 4], (k, 3)), rng.uniform(-np.pi, np.pi, (k, 1)),
                              np.zeros((k, 2))], axis=1)
    boxes = objects[rng.integers(0, k, n)].copy()
    boxes[:, :3] += rng.normal(0, 0.4, (n, 3))
    boxes[:, 3:6] = np.abs(boxes[:, 3:6] + rng.normal(0, 0.1, (n, 3)))
    boxes[:, 6] += rng.normal(0, 0.2, n)
    return boxes.astype(np.float32)


# --- peers: voxelisation ------------------------------------------------------------------


def torch_voxelize(points: torch.Tensor, voxel_size, pc_range, max_points: int, max_voxels: int):
    """spconv's semantics with torch ops: ``torch.unique`` over linear cell indices."""
    vs = torch.tensor(voxel_size, dtype=torch.float32)
    lo, hi = torch.tensor(pc_range[:3], dtype=torch.float32), torch.tensor(pc_range[3:], dtype=torch.float32)
    t = (hi - lo) / vs
    grid = (t.trunc() + ((t - t.trunc()) >= 0.5)).long()  # C round (half away from zero)
    cells = torch.floor((points[:, :3] - lo) / vs)
    inside = ((cells >= 0) & (cells < grid)).all(1)
    idx = inside.nonzero().squeeze(1)
    c = cells[idx].long()
    lin = (c[:, 2] * grid[1] + c[:, 1]) * grid[0] + c[:, 0]
    uniq, inv = torch.unique(lin, return_inverse=True)
    first = torch.full((len(uniq),), len(idx), dtype=torch.long).scatter_reduce_(
        0, inv, torch.arange(len(idx)), "amin")
    rank = torch.empty_like(first)
    rank[torch.argsort(first)] = torch.arange(len(first))
    vid = rank[inv]
    keep = vid < max_voxels
    idx, vid, c = idx[keep], vid[keep], c[keep]
    order = torch.argsort(vid, stable=True)
    vid_sorted = vid[order]
    counts = torch.bincount(vid_sorted, minlength=min(len(uniq), max_voxels))
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(order)) - starts[vid_sorted]
    sel = slot < max_points
    m = len(counts)
    voxels = torch.zeros((m, max_points, points.shape[1]), dtype=torch.float32)
    voxels[vid_sorted[sel], slot[sel]] = points[idx[order[sel]]]
    coords = torch.zeros((m, 3), dtype=torch.int32)
    coords[vid_sorted] = c[order].flip(1).int()
    return voxels, coords, counts.clamp(max=max_points).int()


def numba_voxelizer(voxel_size, pc_range, num_features: int, max_points: int, max_voxels: int):
    """SECOND's numba loop; the dense cell -> voxel grid is kept between calls and only
    its used cells are reset (as spconv does)."""
    import numba

    vs = np.asarray(voxel_size, np.float32)
    lo = np.asarray(pc_range[:3], np.float32)
    t = (np.asarray(pc_range[3:], np.float32) - lo) / vs
    grid = (np.trunc(t) + (t - np.trunc(t) >= 0.5)).astype(np.int64)
    dense = np.full((grid[2], grid[1], grid[0]), -1, np.int32)

    @numba.njit(cache=False, nogil=True)
    def kernel(points, vs, lo, grid, dense, voxels, coords, num):
        m = 0
        for i in range(points.shape[0]):
            c = np.empty(3, np.int64)
            ok = True
            for k in range(3):
                v = np.floor((points[i, k] - lo[k]) / vs[k])
                if not (v >= 0 and v < grid[k]):
                    ok = False
                    break
                c[k] = np.int64(v)
            if not ok:
                continue
            vid = dense[c[2], c[1], c[0]]
            if vid == -1:
                if m >= voxels.shape[0]:
                    continue
                vid = m
                m += 1
                dense[c[2], c[1], c[0]] = vid
                coords[vid, 0], coords[vid, 1], coords[vid, 2] = c[2], c[1], c[0]
            n = num[vid]
            if n < voxels.shape[1]:
                voxels[vid, n] = points[i]
                num[vid] = n + 1
        for j in range(m):
            dense[coords[j, 0], coords[j, 1], coords[j, 2]] = -1
        return m

    def run(points: np.ndarray):
        voxels = np.zeros((max_voxels, max_points, num_features), np.float32)
        coords = np.zeros((max_voxels, 3), np.int32)
        num = np.zeros(max_voxels, np.int32)
        m = kernel(points, vs, lo, grid, dense, voxels, coords, num)
        return voxels[:m], coords[:m], num[:m]

    return run


# --- peers: IoU and NMS -------------------------------------------------------------------


def polygons(boxes: np.ndarray) -> np.ndarray:
    b = boxes.astype(np.float64)
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    u = np.array([-0.5, 0.5, 0.5, -0.5]) * b[:, 3:4]
    v = np.array([-0.5, -0.5, 0.5, 0.5]) * b[:, 4:5]
    return shapely.polygons(np.stack([b[:, 0:1] + u * c - v * s, b[:, 1:2] + u * s + v * c], axis=-1))


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU matrix with shapely 2: STRtree candidate pairs, vectorised intersections."""
    pa, pb = polygons(a), polygons(b)
    ia, ib = shapely.STRtree(pb).query(pa, predicate="intersects")
    inter = shapely.area(shapely.intersection(pa[ia], pb[ib]))
    area_a, area_b = shapely.area(pa), shapely.area(pb)
    out = np.zeros((len(a), len(b)), np.float64)
    union = area_a[ia] + area_b[ib] - inter
    out[ia, ib] = np.where(union > 0, inter / np.where(union > 0, union, 1), 0)
    return out


def shapely_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy NMS on a shapely STRtree IoU matrix."""
    iou = shapely_iou(boxes, boxes)
    order = np.argsort(-scores, kind="stable")
    suppressed = np.zeros(len(boxes), bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > threshold
    return np.array(keep, np.int64)


def numba_circle_nms():
    """CenterPoint's ``circle_nms`` (numba), with ``thresh`` a squared distance."""
    import numba

    @numba.njit(cache=False)
    def kernel(dets, thresh):
        x1, y1, scores = dets[:, 0], dets[:, 1], dets[:, 2]
        order = np.argsort(-scores, kind="mergesort")
        suppressed = np.zeros(dets.shape[0], np.int32)
        keep = []
        for _i in range(dets.shape[0]):
            i = order[_i]
            if suppressed[i] == 1:
                continue
            keep.append(i)
            for _j in range(_i + 1, dets.shape[0]):
                j = order[_j]
                if suppressed[j] == 1:
                    continue
                dist = (x1[i] - x1[j]) ** 2 + (y1[i] - y1[j]) ** 2
                if dist <= thresh:
                    suppressed[j] = 1
        return keep

    return lambda centers, scores, d: np.array(
        kernel(np.concatenate([centers, scores[:, None]], 1).astype(np.float64), d * d), np.int64)


# --- rows ---------------------------------------------------------------------------------


def row(op: str, workload: str, ours: tuple[float, float], peer: str, theirs: tuple[float, float], threads: int,
        simd: str) -> dict:
    """A table row from (wall, cpu) medians; ratio = peer / ours (> 1: we are faster)."""
    return {"op": op, "workload": workload, "threads": threads, "simd": simd, "ours ms": round(ours[0], 3), "peer": peer,
            "peer ms": round(theirs[0], 3), "ratio": round(theirs[0] / ours[0], 2),
            "ours cpu ms": round(ours[1], 3), "peer cpu ms": round(theirs[1], 3),
            "cpu ratio": round(theirs[1] / max(ours[1], 1e-6), 2)}


def same(ours, theirs, what: str) -> None:
    for a, b in zip(ours, theirs):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or not np.array_equal(a, b):
            raise AssertionError(f"{what}: peer output differs from ours")


def bench_voxelize(points: np.ndarray, name: str, cfg: dict, threads: list[int], repeats: int) -> list[dict]:
    from spconv.pytorch.utils import PointToVoxel

    vs, p, m = cfg["voxel_size"], cfg["max_points"], cfg["max_voxels"]
    ours = lambda: ops.voxelize(points, vs, RANGE, p, m)  # noqa: E731
    pts_t = torch.from_numpy(points)
    gen = PointToVoxel(list(vs), list(RANGE), points.shape[1], m, p)
    numba_run = numba_voxelizer(vs, RANGE, points.shape[1], p, m)
    peers = {
        "spconv PointToVoxel": lambda: gen(pts_t),
        "torch.unique voxeliser": lambda: torch_voxelize(pts_t, vs, RANGE, p, m),
        "numba loop (dense grid)": lambda: numba_run(points),
    }
    want = ours()
    for peer, fn in peers.items():
        same(want, [np.asarray(t) for t in fn()], f"{name}/{peer}")
    workload = f"{len(points):,} pts, {vs[0]}x{vs[1]}x{vs[2]}, P={p}, {len(want[2]):,}/{m:,} voxels"
    rows = []
    for n in threads:
        ops.set_num_threads(n)
        torch.set_num_threads(n)
        names = list(peers) if n == 1 else ["spconv PointToVoxel"]
        times = interleaved([ours] + [peers[k] for k in names], repeats)
        rows += [row(name, workload, times[0], k, t, n, path_of("voxel")) for k, t in zip(names, times[1:])]
    return rows


def bench_iou(sizes: list[int], threads: list[int], repeats: int) -> list[dict]:
    rows = []
    for n in sizes:
        a, b = detection_boxes(n, seed=1), detection_boxes(n, seed=1)
        b[:, :2] += np.float32(0.2)
        if np.abs(ops.boxes_iou_bev(a, b) - shapely_iou(a, b)).max() > 1e-5:
            raise AssertionError("iou: shapely differs from ours")
        for t in threads:
            ops.set_num_threads(t)
            ours, theirs = interleaved([lambda: ops.boxes_iou_bev(a, b), lambda: shapely_iou(a, b)],
                                       max(repeats // (n // 200), 3))
            rows.append(row(f"iou {n}", f"{n}x{n} boxes, {n // 10} objects", ours, "shapely STRtree", theirs, t,
                            path_of("iou")))
    return rows


def bench_nms(n: int, repeats: int) -> list[dict]:
    boxes = detection_boxes(n, seed=2)
    scores = np.random.default_rng(3).uniform(size=n).astype(np.float32)
    ops.set_num_threads(1)
    same([ops.nms_bev(boxes, scores, 0.2)], [shapely_nms(boxes, scores, 0.2)], "nms")
    ours, theirs = interleaved([lambda: ops.nms_bev(boxes, scores, 0.2), lambda: shapely_nms(boxes, scores, 0.2)],
                               repeats)
    rows = [row("nms_bev", f"{n} boxes, IoU > 0.2", ours, "shapely STRtree + greedy", theirs, 1, path_of("nms"))]
    circle = numba_circle_nms()
    centers = boxes[:, :2].copy()
    same([ops.circle_nms(centers, scores, 1.0)], [circle(centers, scores, 1.0)], "circle_nms")
    ours, theirs = interleaved([lambda: ops.circle_nms(centers, scores, 1.0), lambda: circle(centers, scores, 1.0)],
                               repeats * 3)
    rows.append(row("circle_nms", f"{n} centres, 1 m", ours, "numba (CenterPoint)", theirs, 1, path_of("nms")))
    return rows


def torch_depth_maps(points: torch.Tensor, lidar2image: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """The torch version of ``points_to_depth_maps``: project, keep on-image points, ``scatter_reduce`` amin."""
    n = lidar2image.shape[0]
    cam = torch.einsum("nij,pj->npi", lidar2image[:, :3, :3], points[:, :3]) + lidar2image[:, None, :3, 3]
    depth = cam[..., 2]
    u, v = cam[..., 0] / depth.clamp(min=1e-5), cam[..., 1] / depth.clamp(min=1e-5)
    col, row = u.floor().long(), v.floor().long()
    valid = (depth > 1e-5) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    flat = (torch.arange(n).view(n, 1) * (h * w) + row * w + col)[valid]
    nearest = torch.full((n * h * w,), float("inf")).scatter_reduce(0, flat, depth[valid], reduce="amin")
    return torch.where(torch.isinf(nearest), torch.zeros_like(nearest), nearest).view(n, h, w)


def depth_cameras(h: int, w: int) -> np.ndarray:
    """Six pinhole cameras around the LiDAR (60 degrees apart), LiDAR -> pixels."""
    mats = []
    for yaw in np.arange(6) * np.pi / 3:
        rot = np.array([[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]])
        k = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]])
        m = np.eye(4)
        m[:3, :3] = k @ rot
        mats.append(m)
    return np.stack(mats).astype(np.float32)


def bench_depth(points: np.ndarray, threads: list[int], repeats: int) -> list[dict]:
    h, w = 256, 704
    mats = depth_cameras(h, w)
    pts_t, mats_t = torch.from_numpy(points[:, :3].copy()), torch.from_numpy(mats)
    # Same pixels and depths up to the float32 rounding of the torch projection: a point within
    # rounding of a pixel border may fall on the other side there (about 0.2% of the pixels).
    ours, theirs = ops.points_to_depth_maps(points, mats, (h, w)), torch_depth_maps(pts_t, mats_t, h, w).numpy()
    both = (ours > 0) & (theirs > 0)
    close = np.isclose(ours[both], theirs[both], rtol=1e-5)
    if ((ours > 0) != (theirs > 0)).sum() > 5e-3 * both.sum() or close.mean() < 0.999:
        raise AssertionError("points_to_depth_maps: differs from the torch version")
    rows = []
    for t in threads:
        ops.set_num_threads(t)
        torch.set_num_threads(t)
        a, b = interleaved([lambda: ops.points_to_depth_maps(points, mats, (h, w)), lambda: torch_depth_maps(pts_t, mats_t, h, w)], repeats)
        rows.append(row("depth_maps", f"{len(points)} pts, 6 x {h}x{w}", a, "torch scatter_reduce amin", b, t, path_of("depth")))
    return rows


def format_table(rows: list[dict]) -> str:
    keys = list(rows[0])
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    lines = ["  ".join(k.ljust(w) for k, w in zip(keys, widths))]
    lines += ["  ".join(str(r[k]).ljust(w) for k, w in zip(keys, widths)) for r in rows]
    return "\n".join(lines)


def goals(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        if r["threads"] != 1:
            continue
        key = r["op"]
        if key in GOALS and r["peer"] in ("spconv PointToVoxel", "shapely STRtree"):
            out.append(f"{key}: {r['ratio']}x wall, {r['cpu ratio']}x cpu vs {r['peer']} (goal >= {GOALS[key]}x): "
                       f"{'met' if r['cpu ratio'] >= GOALS[key] else 'NOT met'} (judged on cpu)")
        if key == "nms_bev":
            out.append(f"nms_bev: {r['ours ms']} ms wall, {r['ours cpu ms']} ms cpu (goal < {NMS_GOAL_MS} ms): "
                       f"{'met' if r['ours ms'] < NMS_GOAL_MS else 'NOT met'} (judged on wall)")
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small workloads, few repeats")
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    args = parser.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    before = (ops.get_num_threads(), torch.get_num_threads())
    n_points, sizes, repeats = (30_000, [200], 3) if args.quick else (300_000, [200, 500, 1000], 15)
    rows: list[dict] = []
    try:
        points = lidar_sweeps(n_points)
        rows += bench_voxelize(points, "voxels", VOXELS, threads, repeats)
        rows += bench_voxelize(points, "pillars", PILLARS, threads, repeats)
        rows += bench_iou(sizes, threads, repeats)
        rows += bench_nms(200 if args.quick else 1000, repeats if args.quick else 7)
        rows += bench_depth(points, threads, repeats)
    finally:
        ops.set_num_threads(before[0])
        torch.set_num_threads(before[1])
    print(header())
    print(format_table(rows))
    for line in goals(rows):
        print(line)
    if note := spin_note(threads):
        print(note)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
