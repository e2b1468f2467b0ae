"""Small-scale subsets and CBGS resampling."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from nuscenes.utils.splits import mini_train, train

from dgfusion.data.sampling import cbgs_indices, sample_classes, subset_indices


def _record(scene, t, labels, valid=None):
    labels = np.asarray(labels, dtype=np.int64)
    return {
        "scene_name": scene,
        "timestamp": float(t),
        "token": f"{scene}-{t}",
        "gt_labels": labels,
        "valid_flag": np.ones(len(labels), dtype=bool) if valid is None else np.asarray(valid, dtype=bool),
    }


def test_percent_subsets_take_every_kth_record_per_scene_order():
    scenes = [train[i] for i in (5, 1, 3)]
    rng = np.random.default_rng(0)
    infos = [_record(s, t, [0]) for s in scenes for t in range(40)]
    shuffled = [infos[i] for i in rng.permutation(len(infos))]  # input order must not matter
    for subset, k in (("10%", 10), ("25%", 4)):
        picked = [shuffled[i] for i in subset_indices(shuffled, subset)]
        assert len(picked) == len(infos) // k
        # Every scene keeps keyframes k apart: (scene, t) sorted order, every k-th from the first.
        ordered = sorted(infos, key=lambda r: (r["scene_name"], r["timestamp"]))
        assert {r["token"] for r in picked} == {r["token"] for r in ordered[::k]}
        assert {r["scene_name"] for r in picked} == set(scenes)
        assert np.array_equal(subset_indices(shuffled, subset), subset_indices(shuffled, subset))
    assert list(subset_indices(shuffled, "full")) == list(range(len(infos)))


def test_mini_subset_is_the_official_mini_train_scenes():
    infos = [_record(mini_train[0], 0, [0]), _record(train[100], 0, [0]), _record(mini_train[3], 5, [1])]
    assert list(subset_indices(infos, "mini")) == [0, 2]
    with pytest.raises(ValueError, match="mini_train"):
        subset_indices([_record(train[100], 0, [0])], "mini")
    with pytest.raises(ValueError, match="subset"):
        subset_indices(infos, "50%")


def test_cbgs_balances_classes_like_mmdet3d():
    # Class 0 in 30 samples, class 1 in 6, class 8 in 3 (one sample holds 0 and 8); -1 and invalid boxes ignored.
    infos = [_record("s", i, [0, 0, -1]) for i in range(27)]
    infos += [_record("s", 100 + i, [1]) for i in range(6)]
    infos += [_record("s", 200 + i, [0, 8]) for i in range(2)] + [_record("s", 300, [0, 8])]
    infos += [_record("s", 400, [3], valid=[False])]
    assert sample_classes(infos[-1]) == set() and sample_classes(infos[-1], use_valid_flag=False) == {3}
    idx = cbgs_indices(infos, seed=1)
    sizes, total = (30, 6, 3), 39  # |S_c| per present class, and their sum
    # mmdetection3d's arithmetic: int(|S_c| * ((1 / C) / (|S_c| / total))) ~ total / C, floored after float error.
    draws = [int(n * ((1 / 3) / (n / total))) for n in sizes]
    assert all(d in (12, 13) for d in draws) and len(idx) == sum(draws)
    starts = np.cumsum([0, *draws])
    for c, a, b in zip((0, 1, 8), starts[:-1], starts[1:]):
        assert all(c in sample_classes(infos[j]) for j in idx[a:b])
    counts = Counter(c for j in idx for c in sample_classes(infos[j]))
    assert counts[1] >= 13 and counts[8] >= 13  # rare classes now as frequent as the common one's draws
    assert np.array_equal(idx, cbgs_indices(infos, seed=1))
    assert not np.array_equal(idx, cbgs_indices(infos, seed=2))
    with pytest.raises(ValueError, match="no record"):
        cbgs_indices([_record("s", 0, [-1])])
