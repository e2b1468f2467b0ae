"""Voxelisation ops against a plain Python loop of spconv's rules and against spconv itself."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys

import numpy as np
import pytest
import torch

from dgfusion.ops import dynamic_voxelize, get_num_threads, set_num_threads, voxelize

VOXEL = (0.2, 0.2, 0.4)
RANGE = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)


def round_half_away(x: np.ndarray) -> np.ndarray:
    """C's ``round`` (numpy's ``np.round`` rounds halves to even)."""
    t = np.trunc(x)
    return t + np.sign(x) * (np.abs(x - t) >= 0.5)


def reference_voxelize(points, voxel_size, pc_range, max_points, max_voxels):
    """spconv ``PointToVoxel`` (CPU) written as the straightforward loop, in float32."""
    pts = np.asarray(points, np.float32)
    vs = np.asarray(voxel_size, np.float32)
    lo = np.asarray(pc_range[:3], np.float32)
    hi = np.asarray(pc_range[3:], np.float32)
    grid = round_half_away((hi - lo) / vs)
    cells = np.floor((pts[:, :3] - lo) / vs)
    ids: dict[tuple[int, int, int], int] = {}
    voxels, coords, counts = [], [], []
    for i in range(pts.shape[0]):
        c = cells[i]
        if not np.all((c >= 0) & (c < grid)):  # NaN compares False
            continue
        key = (int(c[2]), int(c[1]), int(c[0]))
        v = ids.get(key)
        if v is None:
            if len(coords) >= max_voxels:
                continue
            v = ids[key] = len(coords)
            coords.append(key)
            voxels.append(np.zeros((max_points, pts.shape[1]), np.float32))
            counts.append(0)
        if counts[v] < max_points:
            voxels[v][counts[v]] = pts[i]
            counts[v] += 1
    f = pts.shape[1]
    return (
        np.array(voxels, np.float32).reshape(-1, max_points, f),
        np.array(coords, np.int32).reshape(-1, 3),
        np.array(counts, np.int32),
    )


def synthetic_cloud(n: int, features: int = 4, seed: int = 0) -> np.ndarray:
    """Points clustered like objects (so voxels hold several points), some outside the range."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform([-60, -60, -6], [60, 60, 4], size=(max(n // 20, 1), 3))
    xyz = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 0.3, (n, 3))
    extra = rng.uniform(0, 1, (n, features - 3))
    return np.concatenate([xyz, extra], axis=1).astype(np.float32)


def assert_same(got, want):
    for g, w, name in zip(got, want, ("voxels", "coords", "num_points")):
        assert g.dtype == w.dtype, name
        assert g.shape == w.shape, name
        np.testing.assert_array_equal(g, w, err_msg=name)


@pytest.mark.parametrize(
    "max_points,max_voxels,features", [(5, 10_000, 4), (1, 10_000, 3), (3, 40, 7), (32, 10_000, 5)]
)
def test_matches_python_loop(max_points, max_voxels, features):
    pts = synthetic_cloud(3000, features)
    pts[::97, 0] = np.nan  # non-finite coordinates drop
    pts[::89, 1] = np.inf
    pts[5, 3 % features] = np.nan  # non-finite features are kept
    got = voxelize(pts, VOXEL, RANGE, max_points, max_voxels)
    assert_same(got, reference_voxelize(pts, VOXEL, RANGE, max_points, max_voxels))
    assert got[0].shape[0] <= max_voxels


def test_hand_computed_rules():
    # Range 0..2.5 with 1 m voxels: C's round gives 3 cells (numpy's np.round would give 2).
    vs, r = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 2.5, 1.0, 1.0)
    pts = np.array(
        [[2.2, 0.5, 0.5], [0.1, 0.1, 0.1], [3.1, 0.5, 0.5], [0.2, 0.2, 0.2], [-0.0, 0.0, 0.0], [1.0, 1.0, 0.5]],
        np.float32,
    )
    voxels, coords, num = voxelize(pts, vs, r, 2, 10)
    np.testing.assert_array_equal(coords, [[0, 0, 2], [0, 0, 0]])  # x = 3.1 and y = 1.0 are outside (x = 2.9 would not be)
    np.testing.assert_array_equal(num, [1, 2])  # (-0, 0, 0) is the third point of voxel 1: over the cap
    np.testing.assert_array_equal(voxels[1], pts[[1, 3]])
    np.testing.assert_array_equal(voxels[0, 1], 0.0)
    # max_voxels = 1: the voxel at the origin never opens.
    _, coords1, num1 = voxelize(pts, vs, r, 2, 1)
    np.testing.assert_array_equal(coords1, [[0, 0, 2]])
    np.testing.assert_array_equal(num1, [1])
    np.testing.assert_array_equal(
        dynamic_voxelize(pts, vs, r), [[0, 0, 2], [0, 0, 0], [-1, -1, -1], [0, 0, 0], [0, 0, 0], [-1, -1, -1]]
    )


def test_dynamic_matches_floor_rule():
    pts = synthetic_cloud(5000, 5, seed=3)
    pts[::50, 2] = np.nan
    got = dynamic_voxelize(pts, VOXEL, RANGE)
    assert got.dtype == np.int32 and got.shape == (5000, 3)
    vs, lo = np.float32(VOXEL), np.float32(RANGE[:3])
    cells = np.floor((pts[:, :3] - lo) / vs)
    grid = round_half_away((np.float32(RANGE[3:]) - lo) / vs)
    inside = np.all((cells >= 0) & (cells < grid), axis=1)
    want = np.where(inside[:, None], cells[:, ::-1], -1)
    np.testing.assert_array_equal(got, want.astype(np.int32))


def test_thread_count_does_not_change_results():
    pts = synthetic_cloud(20_000, 5, seed=1)
    before = get_num_threads()
    try:
        runs = []
        for n in (1, 2, 3):
            set_num_threads(n)
            assert get_num_threads() == n
            runs.append((voxelize(pts, VOXEL, RANGE, 10, 5000), dynamic_voxelize(pts, VOXEL, RANGE)))
    finally:
        set_num_threads(before)
    for (vox, dyn) in runs[1:]:
        assert_same(vox, runs[0][0])
        np.testing.assert_array_equal(dyn, runs[0][1])


def _child(queue, pts):
    out = voxelize(pts, VOXEL, RANGE, 5, 1000)
    queue.put([a.tolist() for a in out])


def test_works_in_forked_child():
    pts = synthetic_cloud(4000, 4, seed=2)
    set_num_threads(2)
    want = voxelize(pts, VOXEL, RANGE, 5, 1000)  # the parent's pool exists before the fork
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, pts))
    proc.start()
    got = queue.get(timeout=60)
    proc.join(timeout=60)
    assert proc.exitcode == 0
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.array(g, w.dtype).reshape(w.shape), w)


def test_torch_float64_and_non_contiguous():
    pts64 = synthetic_cloud(2000, 4, seed=4).astype(np.float64)
    want = voxelize(pts64.astype(np.float32), VOXEL, RANGE, 4, 500)
    wide = np.zeros((2000, 8))
    wide[:, ::2] = pts64  # a strided view
    assert_same(voxelize(wide[:, ::2], VOXEL, RANGE, 4, 500), want)
    got = voxelize(torch.from_numpy(pts64), torch.tensor(VOXEL), list(RANGE), 4, 500)
    assert all(isinstance(t, torch.Tensor) for t in got)
    assert [t.dtype for t in got] == [torch.float32, torch.int32, torch.int32]
    assert_same([t.numpy() for t in got], want)
    dyn = dynamic_voxelize(torch.from_numpy(pts64), VOXEL, RANGE)
    assert isinstance(dyn, torch.Tensor) and dyn.dtype == torch.int32


def test_empty_inputs():
    voxels, coords, num = voxelize(np.zeros((0, 5), np.float32), VOXEL, RANGE, 7, 100)
    assert voxels.shape == (0, 7, 5) and coords.shape == (0, 3) and num.shape == (0,)
    assert dynamic_voxelize(np.zeros((0, 4)), VOXEL, RANGE).shape == (0, 3)
    # All points outside, or no voxel allowed.
    pts = synthetic_cloud(100, 4)
    assert voxelize(pts + 1000, VOXEL, RANGE, 7, 100)[0].shape == (0, 7, 4)
    assert voxelize(pts, VOXEL, RANGE, 7, 0)[1].shape == (0, 3)


@pytest.mark.parametrize(
    "kwargs,error,name",
    [
        (dict(points=np.zeros((4, 2))), ValueError, "points"),
        (dict(points=np.zeros(12)), ValueError, "points"),
        (dict(points=np.zeros((2, 3, 4))), ValueError, "points"),
        (dict(points=np.array([["a", "b", "c"]])), TypeError, "points"),
        (dict(points=np.zeros((4, 3), complex)), TypeError, "points"),
        (dict(points=[[1.0, 2.0], [3.0]]), TypeError, "points"),
        (dict(voxel_size=(0.2, 0.0, 0.4)), ValueError, "voxel_size"),
        (dict(voxel_size=(0.2, -0.2, 0.4)), ValueError, "voxel_size"),
        (dict(voxel_size=(0.2, 0.2)), ValueError, "voxel_size"),
        (dict(voxel_size=(0.2, np.nan, 0.4)), ValueError, "voxel_size"),
        (dict(voxel_size="abc"), TypeError, "voxel_size"),
        (dict(point_cloud_range=(0, 0, 0, 1, -1, 1)), ValueError, "point_cloud_range"),
        (dict(point_cloud_range=(0, 0, 0, 1, 1, 0)), ValueError, "point_cloud_range"),
        (dict(point_cloud_range=(0, 0, 0, 1, 1)), ValueError, "point_cloud_range"),
        (dict(point_cloud_range=(0, 0, 0, np.inf, 1, 1)), ValueError, "point_cloud_range"),
        (dict(max_points_per_voxel=0), ValueError, "max_points_per_voxel"),
        (dict(max_points_per_voxel=-3), ValueError, "max_points_per_voxel"),
        (dict(max_points_per_voxel=2.5), TypeError, "max_points_per_voxel"),
        (dict(max_voxels=-1), ValueError, "max_voxels"),
        (dict(max_voxels="10"), TypeError, "max_voxels"),
        (dict(voxel_size=(1e-12, 1e-12, 1e-12)), ValueError, "voxel_size"),  # grid too large
        (dict(max_voxels=2**64), ValueError, "max_voxels"),
        (dict(max_points_per_voxel=2**64), ValueError, "max_points_per_voxel"),
        (dict(points=torch.zeros((4, 4), device="meta")), TypeError, "points"),
    ],
)
def test_bad_input_names_the_argument(kwargs, error, name):
    args = dict(points=np.zeros((4, 4), np.float32), voxel_size=VOXEL, point_cloud_range=RANGE,
                max_points_per_voxel=5, max_voxels=10)
    args.update(kwargs)
    with pytest.raises(error, match=name):
        voxelize(**args)
    if set(kwargs) <= {"points", "voxel_size", "point_cloud_range"}:
        with pytest.raises(error, match=name):
            dynamic_voxelize(args["points"], args["voxel_size"], args["point_cloud_range"])


def heuristic_overcommit() -> bool:
    """Linux refuses single allocations beyond RAM + swap only in overcommit mode 0."""
    try:
        return open("/proc/sys/vm/overcommit_memory").read().strip() == "0"
    except OSError:
        return False


@pytest.mark.skipif(not heuristic_overcommit(), reason="needs Linux heuristic overcommit to refuse huge buffers")
def test_unallocatable_output_is_an_error_not_an_abort():
    # One voxel of 10**12 slots of 4 float32: the size asked for is in the message.
    with pytest.raises(MemoryError, match=f"max_points_per_voxel: cannot allocate {10**12 * 4 * 4} bytes"):
        voxelize(np.zeros((4, 4), np.float32), VOXEL, RANGE, 10**12, 10)
    # A large slot count that fits works: only min(P, N) slots are tracked per voxel.
    voxels, _, num = voxelize(np.zeros((4, 4), np.float32), VOXEL, RANGE, 1000, 10)
    assert voxels.shape == (1, 1000, 4) and num.tolist() == [4]


def big_voxels(points, max_points=200):
    """A voxel buffer of over 4 MB (recycled sizes) from a small cloud: many slots a voxel."""
    return voxelize(points, VOXEL, RANGE, max_points, 100_000)


def test_output_memory_is_recycled_once_freed():
    pts = synthetic_cloud(6000, 5)
    first = big_voxels(pts)
    assert first[0].nbytes >= 4 << 20
    want = [np.array(a, copy=True) for a in first]
    address = first[0].ctypes.data
    del first
    again = big_voxels(pts)
    assert again[0].ctypes.data == address  # the freed buffer served the next call
    assert_same(again, want)


def test_live_outputs_are_never_overwritten():
    pts = synthetic_cloud(6000, 5)
    first = big_voxels(pts)
    want = np.array(first[0], copy=True)
    tensor = voxelize(torch.from_numpy(pts), VOXEL, RANGE, 200, 100_000)[0]  # shares its array's memory
    first[0][:] = -1.0  # outputs are writable and their own
    other = big_voxels(synthetic_cloud(6000, 5, seed=1))
    again = big_voxels(pts)
    addresses = {a.ctypes.data for a in (first[0], other[0], again[0])} | {tensor.data_ptr()}
    assert len(addresses) == 4
    assert (first[0] == -1.0).all()
    np.testing.assert_array_equal(tensor.numpy(), want)
    np.testing.assert_array_equal(again[0], want)


def test_concurrent_calls_from_python_threads():
    """The GIL is released in the kernel: concurrent calls share the cached working memory
    and the buffer pool only through try-locks, and each gets its own, correct output."""
    from concurrent.futures import ThreadPoolExecutor

    clouds = [synthetic_cloud(4000, 5, seed=s) for s in range(4)]
    want = [[np.array(a, copy=True) for a in big_voxels(c)] for c in clouds]

    def run(i):
        out = big_voxels(clouds[i % 4])
        return i % 4, [np.array(a, copy=True) for a in out]  # `out` goes back to the pool

    with ThreadPoolExecutor(4) as pool:
        for i, got in pool.map(run, range(24)):
            assert_same(got, want[i])


@pytest.mark.skipif(not hasattr(__import__("resource"), "getrusage"), reason="needs getrusage")
def test_large_outputs_are_not_faulted_in_again():
    """glibc unmaps blocks of 32 MB and more on free; a recycled buffer's pages stay mapped."""
    import resource

    pts = synthetic_cloud(2000, 5)
    pages = big_voxels(pts, max_points=4000)[0].nbytes // 4096
    assert pages * 4096 >= 40 << 20
    faults = []
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        big_voxels(pts, max_points=4000)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    assert min(faults) < pages // 10, (faults, pages)


def test_thread_count_validation():
    before = get_num_threads()
    for bad in (0, 1025, 2**64):
        with pytest.raises(ValueError, match="n"):
            set_num_threads(bad)
    with pytest.raises(TypeError, match="n"):
        set_num_threads(1.5)
    assert get_num_threads() == before


def test_thread_count_from_the_environment():
    # DGFUSION_NUM_THREADS is read while no count was set: capped at 1024, and ignored
    # (the CPU count, as with no variable) when it is not a positive integer. A fresh
    # interpreter, as this one may have set a count.
    code = """
import os, dgfusion.ops as o
os.environ.pop("DGFUSION_NUM_THREADS", None)
counts = [o.get_num_threads()]
for value in ("100000", "3", "0", "many"):
    os.environ["DGFUSION_NUM_THREADS"] = value
    counts.append(o.get_num_threads())
print(*counts)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    cpus, *counts = map(int, out.split())
    assert counts == [1024, 3, cpus, cpus]


def test_an_axis_of_no_cells_drops_every_point():
    # round(0.4 / 1.0) = 0 cells along x, as spconv counts them: every point drops.
    points = np.random.default_rng(0).uniform(0, 0.4, (50, 4)).astype(np.float32)
    voxels, coords, num = voxelize(points, (1.0, 1.0, 1.0), (0, 0, 0, 0.4, 10, 10), 5, 10)
    assert voxels.shape == (0, 5, 4) and coords.shape == (0, 3) and num.shape == (0,)
    assert (dynamic_voxelize(points, (1.0, 1.0, 1.0), (0, 0, 0, 0.4, 10, 10)) == -1).all()


# --- real scan and spconv ---------------------------------------------------------------


def real_scan(fixtures_dir) -> np.ndarray:
    paths = sorted((fixtures_dir / "nuscenes_demo").glob("*LIDAR_TOP*.pcd.bin"))
    if not paths:
        pytest.skip("nuScenes demo LiDAR scan not found")
    return np.fromfile(paths[0], dtype=np.float32).reshape(-1, 5)


def test_real_scan_matches_python_loop(fixtures_dir):
    pts = real_scan(fixtures_dir)
    assert pts.shape == (34688, 5)
    got = voxelize(pts, VOXEL, RANGE, 10, 20_000)
    assert_same(got, reference_voxelize(pts, VOXEL, RANGE, 10, 20_000))
    assert got[0].shape[0] > 5000 and got[2].max() > 1


@pytest.fixture(scope="module")
def point_to_voxel():
    try:
        from spconv.pytorch.utils import PointToVoxel
    except Exception as exc:  # not installed, or no binary for this platform
        pytest.skip(f"spconv unavailable: {exc}")

    def run(pts, voxel_size, pc_range, max_points, max_voxels):
        gen = PointToVoxel(list(voxel_size), list(pc_range), pts.shape[1], max_voxels, max_points)
        return tuple(t.numpy() for t in gen(torch.from_numpy(pts)))

    return run


SPCONV_CASES = [
    ((0.2, 0.2, 0.4), RANGE, 10, 20_000),  # voxels
    ((0.2, 0.2, 8.0), RANGE, 32, 30_000),  # pillars
    ((0.3, 0.3, 0.5), (-20.0, -30.0, -3.0, 25.0, 30.0, 2.0), 3, 2_000),  # max_voxels binds
    ((1.0, 1.0, 1.0), (0.0, 0.0, -3.0, 20.5, 20.5, 2.5), 4, 5_000),  # half-cell ranges: C round
]


@pytest.mark.parametrize("voxel_size,pc_range,max_points,max_voxels", SPCONV_CASES)
def test_real_scan_matches_spconv(fixtures_dir, point_to_voxel, voxel_size, pc_range, max_points, max_voxels):
    pts = real_scan(fixtures_dir)
    want = point_to_voxel(pts, voxel_size, pc_range, max_points, max_voxels)
    assert_same(voxelize(pts, voxel_size, pc_range, max_points, max_voxels), want)


@pytest.mark.parametrize("voxel_size,pc_range,max_points,max_voxels", SPCONV_CASES)
def test_synthetic_matches_spconv(point_to_voxel, voxel_size, pc_range, max_points, max_voxels):
    pts = synthetic_cloud(20_000, 4, seed=5)
    pts[::101, 0] = np.nan
    pts[::103, 2] = -np.inf
    want = point_to_voxel(pts, voxel_size, pc_range, max_points, max_voxels)
    assert_same(voxelize(pts, voxel_size, pc_range, max_points, max_voxels), want)
