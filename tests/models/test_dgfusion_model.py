"""The DGFusion detector: training steps, loss weighting, ``last_matches`` and the ablation switches."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_toys import make_batch, make_sample

from dgfusion.config import bevfusion_small, dgfusion_paper, dgfusion_small
from dgfusion.models import build_detector
from dgfusion.models.bevfusion import BEVFusion
from dgfusion.models.dgfusion.detector import INSTANCE_LOSS_KEYS, DGFusion


def small(**overrides) -> "DGFusion":
    cfg = dgfusion_small()
    cfg.dgfusion = dataclasses.replace(cfg.dgfusion, **overrides)
    torch.manual_seed(0)
    return build_detector(cfg)


# Pairs from the first step: every proposal kept, any overlap (even none) makes an EIP.
FORCED = dict(gamma=0.0, eta=0.0, grouping="none")


def random_maps(model: DGFusion, batch_size: int = 1, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    cfg, grid = model.cfg, model.bev_grid
    fl = torch.randn(batch_size, cfg.lidar.out_channels, grid.height, grid.width, generator=gen)
    fc = torch.randn(batch_size, cfg.camera.out_channels, grid.height, grid.width, generator=gen)
    return fl, fc


def test_paper_config_values():
    dg = dgfusion_paper().dgfusion
    assert (dg.gamma, dg.eta, dg.grouping, dg.key_samples) == (0.7, 0.7, "cbgs", "center_midpoints")
    assert dg.loss_weights == (0.99, 1e-4, 1e-4, 1e-2)
    assert dg.use_instance_match and dg.use_pgie and dg.use_igpe
    assert len(dg.proposal_tasks) == 6 and dg.proposal_channels == 64
    with pytest.raises(ValueError, match="dgfusion.gamma"):
        dataclasses.replace(dg, gamma=1.5)
    with pytest.raises(ValueError, match="dgfusion.grouping"):
        dataclasses.replace(dg, grouping=(0, 1))


@pytest.mark.slow
def test_training_step_with_empty_eip_weights_the_head_losses():
    """gamma 0.7 with untrained heads: no proposals, no pairs; the maps pass through
    unchanged, so the head losses are 0.99 x those of a BEVFusion with the same weights."""
    model = small().train()
    baseline = BEVFusion(bevfusion_small().model).train()
    missing, unexpected = baseline.load_state_dict(model.state_dict(), strict=False)
    assert not missing and all(k.split(".")[0] in ("ifg", "pgie", "igpe", "cos_loss") for k in unexpected)
    batch = make_batch(dgfusion_small(), batch_size=1, num_boxes=5)
    torch.manual_seed(1)
    losses = model(batch)
    torch.manual_seed(1)
    reference = baseline(batch)
    assert set(losses) == set(reference) | set(INSTANCE_LOSS_KEYS)
    for key, value in reference.items():
        torch.testing.assert_close(losses[key], 0.99 * value)
    assert all(len(m.eip) == 0 and len(m.c_hip) == 0 and len(m.l_hip) == 0 for m in model.last_matches)
    assert losses["loss_cos"] == 0.0  # the historical maximum, still at its start value
    assert 0 < losses["loss_lidar_proposals"] < 1 and 0 < losses["loss_camera_proposals"] < 1  # weighted by 1e-4
    sum(losses.values()).backward()
    assert model.ifg.lidar_head.shared[0].weight.grad.abs().sum() > 0
    assert model.ifg.camera_head.shared[0].weight.grad.abs().sum() > 0
    # Every parameter is in the graph even without pairs (so DDP needs no unused-parameter search).
    unused = [name for name, p in model.named_parameters() if p.grad is None]
    assert not unused, unused
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


@pytest.mark.slow
def test_training_step_with_forced_eip_trains_every_module_and_records_matches():
    model = small(**FORCED).train()
    batch = make_batch(dgfusion_small(), batch_size=1, num_boxes=5)
    losses = model(batch)
    (m,) = model.last_matches
    assert len(m.eip) > 0 and len(m.eip) + len(m.c_hip) > 0
    assert m.lidar_centres.shape == (len(m.lidar_labels), 2) and m.camera_centres.shape == (len(m.camera_labels), 2)
    l4 = model.dg.loss_weights[3]
    assert 0 < losses["loss_cos"] <= 2 * l4
    torch.testing.assert_close(model.cos_loss.historical_max * l4, losses["loss_cos"].detach())
    sum(losses.values()).backward()
    assert model.pgie.point_squeeze.weight.grad.abs().sum() > 0
    if len(m.l_hip) > 0:
        assert model.igpe.point_excitation.weight.grad.abs().sum() > 0
    model.eval()
    with torch.no_grad():
        detections = model(batch)
    assert len(detections) == 1 and detections[0].boxes.shape[1] == 9


def test_enhance_with_pairs_changes_both_maps():
    model = small(**FORCED).train()
    batch = make_batch(dgfusion_small(), batch_size=2, num_boxes=3)
    fl, fc = random_maps(model, 2)
    fl_out, fc_out, losses = model.enhance(fl, fc, batch)
    assert fl_out.shape == fl.shape and fc_out.shape == fc.shape
    assert set(losses) == set(INSTANCE_LOSS_KEYS)
    changed_c = [not torch.equal(fc_out[b], fc[b]) for b in range(2)]
    changed_l = [not torch.equal(fl_out[b], fl[b]) for b in range(2)]
    for b, m in enumerate(model.last_matches):
        assert changed_c[b] == (len(m.eip) + len(m.c_hip) > 0)
        assert changed_l[b] == (len(m.l_hip) > 0)
    assert any(changed_c) and any(changed_l)


def test_ablation_switches():
    fl_fc = None
    batch = None
    for overrides, check in (
        (dict(use_pgie=False), "pgie"),
        (dict(use_igpe=False), "igpe"),
        (dict(use_pgie=False, use_igpe=False), "both"),
    ):
        model = small(**FORCED, **overrides).train()
        batch = batch or make_batch(dgfusion_small(), batch_size=1, num_boxes=3)
        fl_fc = fl_fc or random_maps(model)
        fl, fc = fl_fc
        fl_out, fc_out, losses = model.enhance(fl, fc, batch)
        assert len(model.last_matches[0].eip) > 0
        if check in ("pgie", "both"):
            assert torch.equal(fc_out, fc) and not hasattr(model, "pgie") and "loss_cos" not in losses
        if check in ("igpe", "both"):
            assert torch.equal(fl_out, fl) and not hasattr(model, "igpe")
        if check == "pgie":
            assert not torch.equal(fl_out, fl)
        if check == "igpe":
            assert not torch.equal(fc_out, fc)
    # Instance match off: the BEVFusion path, no extra modules or losses.
    model = small(use_instance_match=False)
    assert not any(hasattr(model, name) for name in ("ifg", "pgie", "igpe", "cos_loss"))
    out = model.enhance(fl, fc, batch)
    assert out[0] is fl and out[1] is fc and out[2] == {}
    assert sum(p.numel() for p in model.parameters()) == sum(p.numel() for p in BEVFusion(bevfusion_small().model).parameters())
    # Key samples set the instance widths (and with them Point_Squeeze / Point_Excitation).
    c_l, c_c = model.cfg.lidar.out_channels, model.cfg.camera.out_channels
    for strategy, s in (("center", 1), ("center_vertices", 5), ("center_midpoints", 5), ("center_vertices_midpoints", 9)):
        model = small(key_samples=strategy)
        assert model.pgie.point_squeeze.in_features == s * c_l and model.igpe.point_excitation.in_features == s * c_c
    # Grouping and eta reach the matcher; gamma the proposal filter; fuse_context_map the camera map.
    assert small(grouping="collision").dipm.grouping == "collision"
    assert small(grouping=(0, 0, 0, 1, 1, 2, 2, 2, 3, 3)).dipm.grouping == [0, 0, 0, 1, 1, 2, 2, 2, 3, 3]
    assert small(eta=0.3).dipm.eta == 0.3
    model = small(gamma=0.0, use_pgie=False, use_igpe=False).train()
    torch.nn.init.normal_(model.ifg.context.value.weight)
    model.enhance(fl, fc, batch)
    assert len(model.last_matches[0].lidar_labels) == 6 * model.dg.proposals_per_task
    model.ifg.gamma = 0.99
    model.enhance(fl, fc, batch)
    assert len(model.last_matches[0].lidar_labels) < 6 * model.dg.proposals_per_task
    model.dg.fuse_context_map = True
    _, fc_out, _ = model.enhance(fl, fc, batch)
    torch.testing.assert_close(fc_out, model.ifg.context(fc))
    assert not torch.equal(fc_out, fc)


def test_historical_max_is_in_checkpoints():
    model = small()
    model.cos_loss.historical_max.fill_(0.25)
    state = model.state_dict()
    assert math.isclose(float(state["cos_loss.historical_max"]), 0.25)
    fresh = small()
    fresh.load_state_dict(state)
    assert math.isclose(float(fresh.cos_loss.historical_max), 0.25)


def test_the_model_keeps_its_own_copy_of_the_config():
    # An ablation script edits one config between builds: earlier models must not change.
    cfg = dgfusion_small()
    first = build_detector(cfg)
    cfg.dgfusion.use_pgie, cfg.dgfusion.loss_weights = False, (1.0, 0.0, 0.0, 0.0)
    second = build_detector(cfg)
    assert first.dg.use_pgie and first.dg.loss_weights == dgfusion_small().dgfusion.loss_weights
    assert not second.dg.use_pgie and not hasattr(second, "pgie")


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("key_samples", "vertices", "dgfusion.key_samples: expected one of"),
        ("grouping", "cbg", "dgfusion.grouping: expected one of"),
        ("grouping", (-1,) * 10, "10 group ids >= 0"),
        ("grouping", (0, 1), "10 group ids >= 0"),
        ("loss_weights", (1.0, 0.0, 0.0), "expected 4 values"),
    ],
)
def test_configs_built_in_python_are_checked_like_yaml(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(dgfusion_small().dgfusion, **{field: value})


def test_config_without_dgfusion_is_rejected():
    with pytest.raises(ValueError, match="cfg.dgfusion"):
        DGFusion(bevfusion_small().model)


@pytest.mark.slow
def test_without_instance_match_the_loss_is_bevfusion_s_exactly():
    """``use_instance_match=False`` is BEVFusion: same modules, same loss terms, no lambda_1
    (a lambda_1 other than 1 makes a scaled copy detectable)."""
    model = small(use_instance_match=False, loss_weights=(0.5, 1e-4, 1e-4, 1e-2)).train()
    baseline = BEVFusion(bevfusion_small().model).train()
    baseline.load_state_dict(model.state_dict())  # strict: exactly BEVFusion's parameters and buffers
    batch = make_batch(dgfusion_small(), batch_size=1, num_boxes=5)
    torch.manual_seed(1)
    losses = model(batch)
    torch.manual_seed(1)
    reference = baseline(batch)
    assert losses.keys() == reference.keys()
    assert [k for k in reference if not torch.equal(losses[k], reference[k])] == []


def test_the_configured_grouping_decides_which_pairs_form():
    """Same weights and maps, three groupings. ``"none"`` lets proposals of different classes
    pair; a class-to-group table keeps exactly the pairs of ``"none"`` whose two classes are
    in one group of it (stage 1 drops cross-group pairs after the IoU assignment)."""
    batch, maps, eip = None, None, {}
    per_class, two_groups = tuple(range(10)), (0, 0, 0, 0, 0, 1, 1, 1, 1, 1)
    for grouping in ("none", per_class, two_groups):
        model = small(gamma=0.0, eta=0.0, grouping=grouping).train()
        batch = batch or make_batch(dgfusion_small(), batch_size=1, num_boxes=3)
        maps = maps or random_maps(model)
        model.enhance(*maps, batch)
        (m,) = model.last_matches
        eip[grouping] = [(i, j, int(m.lidar_labels[i]), int(m.camera_labels[j])) for i, j in m.eip.tolist()]
        if grouping == per_class:  # the hard pairs obey it too
            for a, b, lidar_first in ((m.c_hip, m.camera_labels, False), (m.l_hip, m.lidar_labels, True)):
                for row in a.tolist():
                    li, ci = (row[0], row[1]) if lidar_first else (row[1], row[0])
                    assert int(m.lidar_labels[li]) == int(m.camera_labels[ci])
    cross = [p for p in eip["none"] if p[2] != p[3]]
    assert cross and len(cross) < len(eip["none"])  # the grouping decides some pairs, not all
    for table in (per_class, two_groups):
        assert eip[table] == [p for p in eip["none"] if table[p[2]] == table[p[3]]], table
    assert eip[two_groups] != eip[per_class]


class _FixedSamples(torch.utils.data.Dataset):
    """Fabricated samples whose voxel features are jittered from torch, numpy and ``random`` on every read."""

    def __init__(self, cfg, n: int):
        self.samples = [make_sample(cfg, num_boxes=3, seed=s) for s in range(n)]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int):
        import random

        import numpy as np

        s = self.samples[i]
        jitter = 0.01 * (torch.rand(()).item() + np.random.rand() + random.random())
        return dataclasses.replace(s, voxels=s.voxels + jitter)


@pytest.mark.slow
def test_dgfusion_resumes_bit_for_bit_with_its_rng(tmp_path):
    """2 steps straight == 1 step + --resume + 1 step: weights (the cosine loss's historical
    maximum included), optimiser, losses and the RNG states at the end."""
    import random

    import numpy as np

    from dgfusion.config import merge
    from dgfusion.engine.train import fit

    cfg = merge(dgfusion_small(), {"train": {"epochs": 1, "batch_size": 1, "warmup_steps": 1, "log_interval": 1, "seed": 5}})
    cfg.dgfusion = dataclasses.replace(cfg.dgfusion, **FORCED)
    torch.set_num_threads(1)

    def run(work, **kw):
        torch.manual_seed(0)
        model = build_detector(cfg)
        result = fit(model, _FixedSamples(cfg, 2), cfg, work, progress=False, **kw)
        rng = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
        return model, result, rng

    straight, full, rng_a = run(tmp_path / "a")
    _, first, _ = run(tmp_path / "b", stop_at_step=1)
    resumed, second, rng_b = run(tmp_path / "b", resume=True)
    assert full.step == 2 and (first.step, second.step) == (1, 2)
    assert first.losses + second.losses == full.losses
    a, b = straight.state_dict(), resumed.state_dict()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    assert float(a["cos_loss.historical_max"]) > 0  # the instance path ran and its buffer was restored
    assert torch.equal(rng_a[0], rng_b[0]) and np.array_equal(rng_a[1], rng_b[1]) and rng_a[2] == rng_b[2]
