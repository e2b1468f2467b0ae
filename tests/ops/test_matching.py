"""DIPM matching (`dgfusion.ops.match_instances`) against a plain Python reference.

The reference follows the issue's wording line by line, with shapely for the rotated
BEV IoU, loops for the conflicts and numpy for the dot products.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from dgfusion import ops
from dgfusion.conventions import CLASS_TO_LABEL

GROUPS = {
    "collision": {"barrier": 1, "pedestrian": 1, "traffic_cone": 1},  # the other seven: 0
    "cbgs": {
        "car": 0, "truck": 1, "construction_vehicle": 1, "bus": 2, "trailer": 2,
        "barrier": 3, "motorcycle": 4, "bicycle": 4, "pedestrian": 5, "traffic_cone": 5,
    },
    "none": {},
}


def group_table(grouping) -> list[int]:
    """Class-to-group list of a strategy, written from the paper's class names."""
    if not isinstance(grouping, str):
        return list(grouping)
    by_label = {CLASS_TO_LABEL[name]: g for name, g in GROUPS[grouping].items()}
    return [by_label.get(label, 0) for label in range(10)]


def polygons(boxes: np.ndarray) -> np.ndarray:
    x, y, dx, dy, yaw = (boxes[:, k].astype(np.float64) for k in (0, 1, 3, 4, 6))
    u = np.array([-0.5, 0.5, 0.5, -0.5])[None] * dx[:, None]
    v = np.array([-0.5, -0.5, 0.5, 0.5])[None] * dy[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    corners = np.stack((x[:, None] + u * c - v * s, y[:, None] + u * s + v * c), axis=-1)
    return shapely.polygons(corners)


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    pa, pb = polygons(a)[:, None], polygons(b)[None, :]
    inter = shapely.area(shapely.intersection(pa, pb))
    union = shapely.area(pa) + shapely.area(pb) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0).reshape(len(a), len(b))


def reference(lb, cb, lf, cf, ll, cl, thr=0.7, grouping="cbgs"):
    """The issue's two stages, literally."""
    g = group_table(grouping)
    n, m = len(lb), len(cb)
    iou = shapely_iou(lb, cb)
    owner: dict[int, tuple[int, float]] = {}
    for i in range(n if m else 0):
        j = int(np.argmax(iou[i]))  # first index on ties
        if iou[i, j] >= thr and (j not in owner or iou[i, j] > owner[j][1]):
            owner[j] = (i, iou[i, j])  # i ascending: a tie keeps the lowest LiDAR index
    eip = sorted((i, j) for j, (i, _) in owner.items() if g[ll[i]] == g[cl[j]])
    eip_iou = [iou[i, j] for i, j in eip]
    c_hip, l_hip, c_sim, l_sim = [], [], [], []
    if eip:
        cams, lids = [j for _, j in eip], [i for i, _ in eip]
        for k in range(m):
            if k in cams:
                continue
            dots = [float(np.dot(cf[k].astype(np.float64), cf[c].astype(np.float64))) for c in cams]
            t = int(np.argmax(dots))
            if g[cl[k]] == g[ll[eip[t][0]]]:
                c_hip.append((k, eip[t][0]))
                c_sim.append(dots[t])
        for i in range(n):
            if i in lids:
                continue
            dots = [float(np.dot(lf[i].astype(np.float64), lf[q].astype(np.float64))) for q in lids]
            t = int(np.argmax(dots))
            if g[ll[i]] == g[cl[eip[t][1]]]:
                l_hip.append((i, eip[t][1]))
                l_sim.append(dots[t])
    return eip, eip_iou, c_hip, c_sim, l_hip, l_sim


def random_scene(rng, n: int, m: int, width: int = 8, extent: float = 12.0):
    """Boxes that overlap often, with exact copies (IoU ties) and integer features (exact dot ties)."""
    def boxes(k):
        b = np.zeros((k, 9), np.float32)
        b[:, 0:2] = rng.uniform(-extent, extent, (k, 2))
        b[:, 3:5] = rng.uniform(0.5, 5.0, (k, 2))
        b[:, 5] = 1.5
        b[:, 6] = rng.uniform(-np.pi, np.pi, k)
        return b

    lb = boxes(n)
    cb = boxes(m)
    if n and m:
        src = rng.integers(0, n, m)
        near = rng.uniform(size=m) < 0.6
        cb[near] = lb[src[near]]
        cb[near, 0:2] += rng.normal(0.0, 0.1, (near.sum(), 2)).astype(np.float32)
        if m > 2:
            cb[-1] = cb[0]  # an exact duplicate camera box: IoU ties
    lf = rng.integers(-3, 4, (n, width)).astype(np.float32)
    cf = rng.integers(-3, 4, (m, width)).astype(np.float32)
    if n > 3:
        lf[1] = lf[0]  # a duplicated feature row: dot-product ties
    ll = rng.integers(0, 10, n)
    cl = rng.integers(0, 10, m)
    if n and m:
        cl[near] = ll[src[near]]
    return lb, cb, lf, cf, ll, cl


def check(got: ops.InstanceMatches, want) -> None:
    eip, eip_iou, c_hip, c_sim, l_hip, l_sim = want
    np.testing.assert_array_equal(got.eip, np.array(eip, np.int64).reshape(-1, 2))
    np.testing.assert_allclose(got.eip_iou, eip_iou, atol=1e-5)
    np.testing.assert_array_equal(got.c_hip, np.array(c_hip, np.int64).reshape(-1, 2))
    np.testing.assert_array_equal(got.l_hip, np.array(l_hip, np.int64).reshape(-1, 2))
    np.testing.assert_array_equal(got.c_hip_similarity, np.array(c_sim, np.float32))
    np.testing.assert_array_equal(got.l_hip_similarity, np.array(l_sim, np.float32))


@pytest.mark.parametrize("grouping", ["cbgs", "collision", "none", [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]])
@pytest.mark.parametrize("seed", range(6))
def test_random_scenes_match_reference(seed, grouping):
    rng = np.random.default_rng(seed)
    n, m = rng.integers(1, 25, 2)
    scene = random_scene(rng, int(n), int(m))
    thr = [0.7, 0.3, 0.0][seed % 3]
    got = ops.match_instances(*scene, iou_threshold=thr, grouping=grouping)
    check(got, reference(*scene, thr=thr, grouping=grouping))


def test_reference_scenes_exercise_every_branch():
    """The random scenes above really contain EIPs, HIPs, filtered pairs and ties."""
    totals = np.zeros(4, int)
    for seed in range(6):
        rng = np.random.default_rng(seed)
        n, m = rng.integers(1, 25, 2)
        eip, _, c_hip, _, l_hip, _ = reference(*random_scene(rng, int(n), int(m)), thr=0.3)
        totals += [len(eip), len(c_hip), len(l_hip), int(n) + int(m) - 2 * len(eip) - len(c_hip) - len(l_hip)]
    assert (totals > 0).all(), totals


def box(x, y, dx=4.0, dy=2.0, yaw=0.0):
    return [x, y, 0.0, dx, dy, 1.5, yaw]


def test_hand_built_conflict_and_ties():
    # LiDAR 0 and 1 both prefer camera 0; LiDAR 1 overlaps it more and wins; LiDAR 0 stays unmatched.
    lidar = np.array([box(0.4, 0.0), box(0.1, 0.0), box(20.0, 0.0)], np.float32)
    camera = np.array([box(0.0, 0.0), box(20.0, 0.0), box(20.0, 0.0)], np.float32)  # cameras 1 and 2 tie
    lf = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    cf = np.array([[1, 0], [0, 1], [1, 1]], np.float32)
    got = ops.match_instances(lidar, camera, lf, cf, [0, 0, 0], [0, 0, 0], iou_threshold=0.7, grouping="none")
    np.testing.assert_array_equal(got.eip, [[1, 0], [2, 1]])  # the tie on LiDAR 2 goes to camera 1
    np.testing.assert_array_equal(got.l_hip, [[0, 0]])  # LiDAR 0 is most like EIP LiDAR 1 -> camera 0
    # Camera 2 (1, 1) ties with EIP cameras 0 (1, 0) and 1 (0, 1): the first EIP row wins -> LiDAR 1.
    np.testing.assert_array_equal(got.c_hip, [[2, 1]])
    np.testing.assert_allclose(got.c_hip_similarity, [1.0])


def test_one_pair_and_empty_sets():
    one = np.array([box(3.0, 4.0, yaw=0.3)], np.float32)
    f = np.ones((1, 5), np.float32)
    got = ops.match_instances(one, one, f, f, [1], [2])  # truck and construction vehicle: one CBGS group
    np.testing.assert_array_equal(got.eip, [[0, 0]])
    np.testing.assert_allclose(got.eip_iou, [1.0], atol=1e-6)
    assert got.c_hip.shape == (0, 2) and got.l_hip.shape == (0, 2)
    none = np.zeros((0, 7), np.float32)
    for lb, cb in ((one, none), (none, one), (none, none)):
        lf, cf = np.ones((len(lb), 5), np.float32), np.ones((len(cb), 3), np.float32)
        got = ops.match_instances(lb, cb, lf, cf, np.zeros(len(lb), int), np.zeros(len(cb), int))
        for field in (got.eip, got.c_hip, got.l_hip):
            assert field.shape == (0, 2) and field.dtype == np.int64
        assert got.eip_iou.shape == got.c_hip_similarity.shape == got.l_hip_similarity.shape == (0,)
    # Plain empty lists work too.
    assert ops.match_instances([], [], [], [], [], []).eip.shape == (0, 2)


def test_all_pairs_filtered_by_groups():
    rng = np.random.default_rng(3)
    lb, _, lf, _, _, _ = random_scene(rng, 6, 0)
    # Identical boxes, but LiDAR says car and camera says pedestrian: no EIP, hence no HIP.
    got = ops.match_instances(lb, lb.copy(), lf, lf.copy(), np.zeros(6, int), np.full(6, 8), grouping="cbgs")
    assert got.eip.shape == (0, 2) and got.c_hip.shape == (0, 2) and got.l_hip.shape == (0, 2)
    # Strategy (c) keeps them all; strategy (a) also (car and pedestrian differ there too: none).
    assert len(ops.match_instances(lb, lb.copy(), lf, lf.copy(), np.zeros(6, int), np.full(6, 8), grouping="none").eip) == 6
    assert len(ops.match_instances(lb, lb.copy(), lf, lf.copy(), np.zeros(6, int), np.full(6, 8), grouping="collision").eip) == 0
    # Barrier and traffic cone share strategy (a)'s group but not (b)'s.
    kw = dict(lidar_labels=np.full(6, 5), camera_labels=np.full(6, 9))
    assert len(ops.match_instances(lb, lb.copy(), lf, lf.copy(), grouping="collision", **kw).eip) == 6
    assert len(ops.match_instances(lb, lb.copy(), lf, lf.copy(), grouping="cbgs", **kw).eip) == 0


def test_explicit_table_and_label_errors():
    one = np.array([box(0.0, 0.0)], np.float32)
    f = np.ones((1, 2), np.float32)
    assert len(ops.match_instances(one, one, f, f, [0], [1], grouping=[7, 7]).eip) == 1
    assert len(ops.match_instances(one, one, f, f, [0], [1], grouping=(7, 8)).eip) == 0
    assert len(ops.match_instances(one, one, f, f, [0], [1], grouping=np.array([3, 3])).eip) == 1
    with pytest.raises(ValueError, match="camera_labels"):
        ops.match_instances(one, one, f, f, [0], [2], grouping=[7, 7])
    with pytest.raises(ValueError, match="lidar_labels"):
        ops.match_instances(one, one, f, f, [-1], [0])
    with pytest.raises(ValueError, match="grouping"):
        ops.match_instances(one, one, f, f, [0], [0], grouping="bogus")
    with pytest.raises(ValueError, match="grouping"):
        ops.match_instances(one, one, f, f, [0], [0], grouping=[])
    with pytest.raises(TypeError, match="grouping"):
        ops.match_instances(one, one, f, f, [0], [0], grouping=3)
    with pytest.raises(TypeError, match="lidar_labels"):
        ops.match_instances(one, one, f, f, [0.5], [0])


def test_shape_errors_name_the_argument():
    two = np.array([box(0.0, 0.0), box(9.0, 0.0)], np.float32)
    f2 = np.ones((2, 4), np.float32)
    with pytest.raises(ValueError, match="lidar_features"):
        ops.match_instances(two, two, np.ones((3, 4), np.float32), f2, [0, 0], [0, 0])
    with pytest.raises(ValueError, match="camera_features"):
        ops.match_instances(two, two, f2, np.ones(8, np.float32), [0, 0], [0, 0])
    with pytest.raises(ValueError, match="camera_labels"):
        ops.match_instances(two, two, f2, f2, [0, 0], [0])
    with pytest.raises(ValueError, match="lidar_boxes"):
        ops.match_instances(two[:, :5], two, f2, f2, [0, 0], [0, 0])
    with pytest.raises(ValueError, match="camera_boxes"):
        bad = two.copy()
        bad[1, 0] = np.nan
        ops.match_instances(two, bad, f2, f2, [0, 0], [0, 0])
    with pytest.raises(ValueError, match="lidar_features"):
        ops.match_instances(two, two, np.full((2, 4), np.inf, np.float32), f2, [0, 0], [0, 0])
    with pytest.raises(ValueError, match="iou_threshold"):
        ops.match_instances(two, two, f2, f2, [0, 0], [0, 0], iou_threshold=float("nan"))
    with pytest.raises(TypeError, match="iou_threshold"):
        ops.match_instances(two, two, f2, f2, [0, 0], [0, 0], iou_threshold="0.7")
    with pytest.raises(ValueError, match="camera_labels"):  # not wrapped to a negative label
        ops.match_instances(two, two, f2, f2, [0, 0], np.array([0, 2**63 + 5], np.uint64))
    with pytest.raises(TypeError, match="lidar_labels"):
        ops.match_instances(two, two, f2, f2, torch.zeros(2, dtype=torch.int64, device="meta"), [0, 0])


def test_torch_in_torch_out_numpy_in_numpy_out():
    rng = np.random.default_rng(11)
    scene = random_scene(rng, 12, 10)
    np_out = ops.match_instances(*scene, iou_threshold=0.3)
    t_out = ops.match_instances(*(torch.from_numpy(np.asarray(a)) for a in scene), iou_threshold=0.3)
    for name in ("eip", "eip_iou", "c_hip", "c_hip_similarity", "l_hip", "l_hip_similarity"):
        a, b = getattr(np_out, name), getattr(t_out, name)
        assert isinstance(a, np.ndarray) and isinstance(b, torch.Tensor), name
        np.testing.assert_array_equal(a, b.numpy())
    assert t_out.eip.dtype == torch.int64 and t_out.eip_iou.dtype == torch.float32
    assert len(np_out.eip) > 0


def test_thread_count_invariance():
    """Large enough for the parallel IoU rows, the parallel dot-product tiles and the two
    stage-2 scans run at once."""
    rng = np.random.default_rng(5)
    scene = random_scene(rng, 600, 600, width=64, extent=60.0)
    lf = rng.normal(size=(600, 64)).astype(np.float32)
    cf = rng.normal(size=(600, 64)).astype(np.float32)
    scene = (scene[0], scene[1], lf, cf, scene[4], scene[5])
    before = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = ops.match_instances(*scene, iou_threshold=0.3, grouping="none")
        ops.set_num_threads(3)
        three = ops.match_instances(*scene, iou_threshold=0.3, grouping="none")
    finally:
        ops.set_num_threads(before)
    # The kernels split work above 2**18 box pairs and 2**22 multiply-adds; the scans run
    # at once when each needs 2**20 (with grouping "none" every unmatched instance has a row).
    assert len(one.c_hip) * len(one.eip) * 64 >= 1 << 22
    assert min(len(one.c_hip), len(one.l_hip)) * len(one.eip) * 64 >= 1 << 20
    for name in ("eip", "eip_iou", "c_hip", "c_hip_similarity", "l_hip", "l_hip_similarity"):
        a, b = getattr(one, name), getattr(three, name)
        assert a.tobytes() == b.tobytes(), name
