"""How much PGIE and IGPE change the BEV maps: the measurement, DGFusion's ``last_enhancement``
and its means in :class:`InstanceActivity`."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_toys import make_batch, make_sample

from dgfusion.config import dgfusion_small
from dgfusion.conventions import BevGrid
from dgfusion.models import build_detector
from dgfusion.models.dgfusion.activity import (
    ENHANCEMENT_KEYS,
    InstanceActivity,
    SampleEnhancement,
    map_change,
    measure_enhancement,
    near_gt_mask,
)

# 4 x 4 cells of 1.5 m; cell (r, c) has its centre at x = -3 + 1.5 (c + 0.5), y = 1.5 (r + 0.5).
GRID = BevGrid(x_min=-3.0, y_min=0.0, x_max=3.0, y_max=6.0, cell=1.5)
# The centre of cell (row 0, col 2). Within 2 m: itself and its 4-neighbours inside the map,
# (0, 1), (0, 3) and (1, 2) at 1.5 m; the diagonals are 2.12 m away. Transposed rows and
# columns or cell corners instead of centres would give other cells.
GT_XY = (0.75, 0.75)
NEAR_CELLS = {(0, 1), (0, 2), (0, 3), (1, 2)}


def test_near_gt_mask_uses_cell_centres_rows_as_y():
    mask = near_gt_mask(GRID, [torch.tensor([GT_XY]), torch.zeros(0, 2)])
    assert mask.shape == (2, 4, 4) and mask.dtype == torch.bool
    assert {tuple(rc) for rc in mask[0].nonzero().tolist()} == NEAR_CELLS
    assert not mask[1].any()  # no GT box, no near cell


def test_map_change_by_hand():
    """One channel of ones; +3 in cell (0, 1) (near the GT centre), +4 in cell (3, 3) (far)."""
    before = torch.ones(1, 1, 4, 4)
    after = before.clone()
    after[0, 0, 0, 1] += 3.0
    after[0, 0, 3, 3] += 4.0
    near = near_gt_mask(GRID, [torch.tensor([GT_XY])])
    relative, cells, share = map_change(before, after, near)[0].tolist()
    assert relative == pytest.approx(5.0 / 4.0)  # ||(3, 4)|| / ||16 ones||
    assert cells == pytest.approx(2 / 16)
    assert share == pytest.approx(3.0 / 7.0)  # per-cell norms 3 (near) and 4 (far)
    # Several channels: a cell counts once, with its L2 norm (3, 4) -> 5.
    before2 = torch.zeros(1, 2, 4, 4)
    before2[0, :, 2, 0] = 1.0
    after2 = before2.clone()
    after2[0, 0, 0, 2] = 3.0
    after2[0, 1, 0, 2] = 4.0
    after2[0, 1, 3, 0] = 5.0
    relative, cells, share = map_change(before2, after2, near)[0].tolist()
    assert relative == pytest.approx(math.sqrt(50.0) / math.sqrt(2.0))
    assert cells == pytest.approx(2 / 16) and share == pytest.approx(0.5)


def test_map_change_edge_cases():
    zero = torch.zeros(3, 1, 4, 4)
    after = zero.clone()
    after[1, 0, 0, 0] = 1.0  # from nothing
    out = map_change(torch.cat((zero[:2], torch.ones(1, 1, 4, 4))), torch.cat((after[:2], torch.ones(1, 1, 4, 4))))
    assert out[0, :2].tolist() == [0.0, 0.0] and math.isnan(out[0, 2])  # nothing before, nothing changed
    assert out[1, 0] == math.inf and out[1, 1] == pytest.approx(1 / 16)
    assert out[2, :2].tolist() == [0.0, 0.0] and math.isnan(out[2, 2])  # no mask given: no share
    # Half-precision maps are compared in float32: a change below float16's step still counts.
    half = torch.ones(1, 1, 4, 4, dtype=torch.float16)
    bumped = half.clone()
    bumped[0, 0, 1, 1] = 1.0009765625  # the next float16 above 1
    assert map_change(half, bumped)[0, 1] == pytest.approx(1 / 16)


def test_measure_enhancement_fills_what_was_measured():
    before = torch.ones(2, 1, 4, 4)
    after = before.clone()
    after[:, 0, 0, 1] += 3.0
    after[:, 0, 3, 3] += 4.0
    gt = [torch.tensor([[*GT_XY, 0.0]]), torch.zeros(0, 9)]
    first, second = measure_enhancement(2, GRID, igpe=(before, after), gt_centres=gt)
    assert first == SampleEnhancement(igpe_change=pytest.approx(1.25), igpe_cells=pytest.approx(2 / 16),
                                      igpe_near_gt_share=pytest.approx(3 / 7), near_gt_cells=pytest.approx(4 / 16))
    # A sample without GT boxes has no near-GT figures (and PGIE, off, has none at all).
    assert second == SampleEnhancement(igpe_change=pytest.approx(1.25), igpe_cells=pytest.approx(2 / 16))
    both = measure_enhancement(2, GRID, pgie=(after, after), igpe=(before, after))
    assert both[0].pgie_change == 0.0 and both[0].pgie_cells == 0.0 and both[0].pgie_near_gt_share is None
    assert both[0].near_gt_cells is None and both[0].igpe_change == pytest.approx(1.25)
    assert measure_enhancement(2, GRID, gt_centres=gt) == [SampleEnhancement(near_gt_cells=0.25), SampleEnhancement()]
    with pytest.raises(ValueError, match="expected"):
        measure_enhancement(2, GRID, igpe=(torch.ones(2, 1, 5, 4), torch.ones(2, 1, 5, 4)))


def test_instance_activity_means_over_the_samples_measured():
    activity = InstanceActivity()
    matches = [make_matches(), make_matches()]
    activity.update(matches)
    activity.update_enhancement([
        SampleEnhancement(0.01, 0.002, 0.2, 0.004, 0.01, None, 0.03),
        SampleEnhancement(0.03, 0.004, 0.4, 0.002, 0.03, 0.1, 0.05),
    ])  # fmt: skip
    s = activity.summary()
    expected = {"pgie_change": 0.02, "pgie_cells": 0.003, "pgie_near_gt_share": 0.3, "igpe_change": 0.003,
                "igpe_cells": 0.02, "igpe_near_gt_share": 0.1, "near_gt_cells": 0.04}
    assert set(ENHANCEMENT_KEYS) == set(expected)
    for key, value in expected.items():
        assert s[key] == pytest.approx(value), key
    assert s["samples"] == 2 and s["eip_nonempty"] == 1.0 and s["eip_mean"] == 1.0  # the old keys as before
    line = activity.format()
    assert "PGIE changes the camera map by 2.00% of its norm in 0.30% of the cells, 30.0% of it near GT" in line
    assert "IGPE changes F_L by 0.30%" in line and "within 2 m of a GT centre: 4.0%" in line
    # A module never measured (switched off) has no keys; training forwards record nothing.
    off = InstanceActivity()
    off.update(matches)
    off.update_enhancement([SampleEnhancement(igpe_change=0.5, igpe_cells=0.1)])
    off.update_enhancement(None)
    assert not any(k.startswith("pgie") or k.startswith("near") for k in off.summary())
    assert off.summary()["igpe_change"] == 0.5 and "PGIE" not in off.format()
    merged = InstanceActivity()
    merged.add(activity)
    merged.add(off)
    assert merged.summary()["igpe_change"] == pytest.approx((0.004 + 0.002 + 0.5) / 3)


def make_matches():
    rows = lambda n: torch.zeros((n, 2), dtype=torch.int64)  # noqa: E731
    from types import SimpleNamespace

    return SimpleNamespace(eip=rows(1), c_hip=rows(0), l_hip=rows(0), lidar_centres=torch.zeros(2, 2),
                           camera_centres=torch.zeros(2, 2))  # fmt: skip


# --------------------------------------------------------------------------- the detector


def small(**overrides):
    cfg = dgfusion_small()
    # Every proposal kept, any overlap makes a pair (as in test_dgfusion_model).
    cfg.dgfusion = dataclasses.replace(cfg.dgfusion, gamma=0.0, eta=0.0, grouping="none", **overrides)
    torch.manual_seed(0)
    return build_detector(cfg)


def random_maps(model, batch_size: int):
    gen = torch.Generator().manual_seed(0)
    h, w = model.bev_grid.height, model.bev_grid.width
    return (torch.randn(batch_size, model.cfg.lidar.out_channels, h, w, generator=gen),
            torch.randn(batch_size, model.cfg.camera.out_channels, h, w, generator=gen))  # fmt: skip


def recorded_maps(model, batch, maps):
    """``{module: (input map, output map)}`` from forward hooks on ``model.pgie`` / ``model.igpe``."""
    seen = {}

    def hook(name):
        def record(module, args, output):
            seen[name] = (args[0].clone(), (output.camera_bev if name == "pgie" else output).clone())
        return record

    handles = [getattr(model, name).register_forward_hook(hook(name)) for name in ("pgie", "igpe") if hasattr(model, name)]
    try:
        with torch.no_grad():
            model.enhance(*maps, batch)
    finally:
        for h in handles:
            h.remove()
    return seen


def near_by_formula(grid: BevGrid, boxes: torch.Tensor) -> torch.Tensor:
    """``(H, W)`` bool: cell centres within 2 m of a box centre, from the grid's definition."""
    x = grid.x_min + (torch.arange(grid.width, dtype=torch.float64) + 0.5) * grid.cell
    y = grid.y_min + (torch.arange(grid.height, dtype=torch.float64) + 0.5) * grid.cell
    bx, by = boxes[:, 0, None, None].double(), boxes[:, 1, None, None].double()
    return (((x[None, None, :] - bx) ** 2 + (y[None, :, None] - by) ** 2) <= 4.0).any(dim=0)


@pytest.mark.parametrize("fuse_context_map", [False, True])  # True: PGIE acts on IFG's context map, not F_C
def test_eval_forward_records_what_the_hooks_see(fuse_context_map):
    model = small(fuse_context_map=fuse_context_map).eval()
    model.measure_enhancement = True
    if fuse_context_map:  # GCNet's value starts at zero (an identity block): make the context map differ from F_C
        torch.nn.init.normal_(model.ifg.context.value.weight)
    batch = make_batch(dgfusion_small(), batch_size=2, num_boxes=3)
    maps = random_maps(model, 2)
    recorded_maps(model, batch, maps)
    # Untrained proposals lie anywhere: put GT boxes at some paired instances, so that part of the
    # change is near GT and part is not (in eval mode the GT is used by the measurement only).
    boxes = []
    for m in model.last_matches:
        centres = torch.cat((m.camera_centres[m.eip[:2, 1]], m.lidar_centres[m.l_hip[:2, 0]]))
        boxes.append(torch.cat((centres, torch.zeros(len(centres), 7)), dim=1))
    batch = dataclasses.replace(batch, gt_boxes=boxes)
    seen = recorded_maps(model, batch, maps)
    assert len(model.last_enhancement) == 2
    shares = {"pgie": [], "igpe": []}
    for b, e in enumerate(model.last_enhancement):
        near = near_by_formula(model.bev_grid, batch.gt_boxes[b])
        assert e.near_gt_cells == pytest.approx(near.double().mean().item())
        for name, (before, after) in seen.items():
            d = (after[b] - before[b]).double()
            assert getattr(e, f"{name}_change") == pytest.approx((d.norm() / before[b].double().norm()).item(), rel=1e-5)
            assert getattr(e, f"{name}_cells") == pytest.approx((d != 0).any(0).double().mean().item())
            per_cell = d.norm(dim=0)
            share = getattr(e, f"{name}_near_gt_share")
            if per_cell.sum() == 0:
                assert share is None
            else:
                shares[name].append(share)
                assert share == pytest.approx((per_cell[near].sum() / per_cell.sum()).item(), rel=1e-5)
    # Pairs formed and the GT placement splits the change: the comparisons are not 0 == 0.
    for name, values in shares.items():
        assert values and all(0 < v < 1 for v in values), (name, values)


def test_switched_off_module_gives_none_and_training_records_nothing():
    model = small(use_pgie=False).eval()
    model.measure_enhancement = True
    batch = make_batch(dgfusion_small(), batch_size=2, num_boxes=3)
    maps = random_maps(model, 2)
    seen = recorded_maps(model, batch, maps)
    assert set(seen) == {"igpe"} and len(model.last_enhancement) == 2
    for e in model.last_enhancement:
        assert e.pgie_change is None and e.pgie_cells is None and e.pgie_near_gt_share is None
        assert e.igpe_change is not None and e.near_gt_cells is not None
    model.train()
    model.enhance(*maps, batch)
    assert model.last_enhancement == [] and len(model.last_matches) == 2


def test_run_inference_adds_the_measurement_up():
    """``evaluate``'s loop: the summary holds the means of the per-sample records."""
    from dgfusion.engine.evaluate import run_inference

    model = small()
    cfg = dgfusion_small()
    dataset = [make_sample(cfg, num_boxes=3, seed=s) for s in range(2)]
    records = []
    model.register_forward_hook(lambda module, args, output: records.extend(module.last_enhancement))
    activity = InstanceActivity()
    run_inference(model, dataset, torch.device("cpu"), progress=False, activity=activity)
    s = activity.summary()
    assert s["samples"] == 2 and len(records) == 2
    assert model.measure_enhancement is False  # on for the loop only
    for key in ("pgie_change", "igpe_change", "near_gt_cells"):
        assert s[key] == pytest.approx(sum(getattr(r, key) for r in records) / 2), key


def test_eval_forward_measures_nothing_unless_asked():
    """Off by default: predict and profile do not pay for the measurement."""
    model = small().eval()
    batch = make_batch(dgfusion_small(), batch_size=2, num_boxes=3)
    recorded_maps(model, batch, random_maps(model, 2))
    assert model.last_enhancement == [] and len(model.last_matches) == 2
