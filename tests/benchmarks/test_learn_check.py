"""The camera-only check of benchmarks/learn_check.py: its recall, object mask and energy contrast."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dgfusion.conventions import BevGrid

from conftest import REPO_ROOT

_PATH = REPO_ROOT / "benchmarks" / "learn_check.py"


@pytest.fixture(scope="module")
def lc():
    spec = importlib.util.spec_from_file_location("learn_check", _PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["learn_check"] = module
    spec.loader.exec_module(module)
    return module


def _box(token, name, x, y, score=None):
    return SimpleNamespace(sample_token=token, detection_name=name, translation=(x, y, 0.0), detection_score=score)


def test_recall_matches_greedily_by_score(lc):
    gt = [_box("a", "car", 0.0, 0.0), _box("a", "car", 5.0, 0.0), _box("a", "traffic_cone", 10.0, 0.0), _box("b", "car", 0.0, 0.0)]
    pred = [
        _box("a", "car", 0.5, 0.0, 0.9),  # TP for car (0, 0)
        _box("a", "car", 0.3, 0.0, 0.8),  # nearest free GT is (5, 0), 4.7 m away: no match
        _box("a", "car", 5.0, 2.5, 0.5),  # 2.5 m from (5, 0): no match at 2 m
        _box("a", "traffic_cone", 10.0, 1.0, 0.05),  # TP below the 0.1 threshold
        _box("b", "traffic_cone", 0.0, 0.0, 0.9),  # right place, wrong class
        _box("a", "car", 4.0, 0.0, 0.2),  # TP for (5, 0) though after the misses
    ]
    evaluator = SimpleNamespace(gt_boxes=SimpleNamespace(all=gt), pred_boxes=SimpleNamespace(all=pred))
    rec = lc.centre_distance_recall(evaluator, 2.0, score_thresholds=(0.0, 0.1, 0.3))
    assert rec["num_gt"] == {"car": 3, "traffic_cone": 1}
    assert rec["score>=0"] == pytest.approx({"all": 3 / 4, "car": 2 / 3, "traffic_cone": 1.0})
    assert rec["score>=0.1"] == pytest.approx({"all": 2 / 4, "car": 2 / 3, "traffic_cone": 0.0})
    assert rec["score>=0.3"] == pytest.approx({"all": 1 / 4, "car": 1 / 3, "traffic_cone": 0.0})


def test_object_cells_cover_footprints_and_small_centres(lc):
    grid = BevGrid(-4.0, -4.0, 4.0, 4.0, 1.0)  # 8 x 8 cells, cell (r, c) centre (c - 3.5, r - 3.5)
    boxes = torch.tensor([
        [0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0, 0.0, 0.0],  # x in [-2, 2], y in [-1, 1]: 4 x 2 cell centres
        [-3.2, 3.3, 0.0, 0.3, 0.3, 1.0, 0.7, 0.0, 0.0],  # a cone: no cell centre inside, its own cell (7, 0)
        [0.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2, 0.0, 0.0],  # turned: x in [-1, 1], y in [-2, 2]
    ])  # fmt: skip
    mask = lc.object_cells(SimpleNamespace(gt_boxes=boxes[:2]), grid)
    expected = np.zeros((8, 8), dtype=bool)
    expected[3:5, 2:6] = True
    expected[7, 0] = True
    np.testing.assert_array_equal(mask, expected)
    turned = lc.object_cells(SimpleNamespace(gt_boxes=boxes[2:]), grid)
    assert turned[2:6, 3:5].all() and turned.sum() == 8


def test_range_normalised_contrast(lc):
    grid = BevGrid(-8.0, -8.0, 8.0, 8.0, 1.0)
    falloff = 10.0 / (1.0 + lc.cell_ranges(grid))  # the LSS falloff alone: no preference once normalised
    mask = np.zeros((16, 16), dtype=bool)
    mask[8, 8:12] = True
    assert lc.energy_contrast([falloff], [mask], grid) == pytest.approx(1.0, rel=0.05)
    boosted = falloff.copy()
    boosted[mask] *= 3.0  # objects three times their ring's energy
    assert lc.energy_contrast([boosted], [mask], grid) > 2.0
    np.testing.assert_allclose(lc.range_normalised(np.full((16, 16), 2.0), grid), 1.0)


def test_dotted_overrides_nest_keys_and_read_values_as_yaml(lc):
    over = lc.dotted_overrides(["camera.use_depth_hints=true", "data.image_size=[128, 352]", "camera.feature_stride=4"])
    assert over == {"camera": {"use_depth_hints": True, "feature_stride": 4}, "data": {"image_size": [128, 352]}}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        lc.dotted_overrides(["camera.use_depth_hints"])


def test_synthetic_reuses_only_data_of_the_same_arguments(lc, tmp_path, monkeypatch):
    made = []
    monkeypatch.setattr(lc, "make_dataset", lambda out, **kw: made.append(kw) or out)
    generator = {"scenes": 4, "samples_per_scene": 4, "seed": 2, "image_size": [96, 176]}
    (tmp_path / "splits.json").write_text(lc.json.dumps({"generator": generator}))
    assert lc.synthetic(tmp_path, True, scenes=4, seed=2, image_size=(96, 176)) == tmp_path and not made
    lc.synthetic(tmp_path, True, scenes=4, seed=3)  # another seed: rendered again
    lc.synthetic(tmp_path, False, scenes=4, seed=2)  # no reuse asked
    assert made == [{"overwrite": True, "scenes": 4, "seed": 3}, {"overwrite": True, "scenes": 4, "seed": 2}]
