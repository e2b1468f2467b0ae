"""The two training schedules of the paper's recipe: lr and beta1 at chosen steps, against
values worked out by hand from OpenPCDet's formulas (``OneCycle`` and ``CosineAnnealing``)."""

from __future__ import annotations

import math

import pytest
import torch

from dgfusion.config import get_config
from dgfusion.engine.optim import build_optimizer, build_scheduler

MOMS = (0.9, 0.8052631)


def _curve(cfg, total: int) -> tuple[list[float], list[float]]:
    """lr and beta1 that each optimiser step of a real AdamW + scheduler uses."""
    model = torch.nn.Linear(2, 1)
    opt = build_optimizer(model, cfg)
    sched = build_scheduler(opt, cfg, total)
    lrs, betas = [], []
    for _ in range(total):
        lrs.append(opt.param_groups[0]["lr"])
        betas.append(opt.param_groups[0]["betas"][0])
        model(torch.ones(1, 2)).sum().backward()
        opt.step()
        sched.step()
    return lrs, betas


def test_stage1_config_is_openpcdet_transfusion_l():
    for name in ("transfusion_l_paper", "transfusion_l_small"):
        cfg = get_config(name)
        t = cfg.train
        assert (t.schedule, t.lr, t.div_factor, t.pct_start, t.momentum_range) == ("onecycle", 1e-3, 10.0, 0.4, MOMS)
        assert (t.epochs, t.weight_decay, t.grad_clip, t.betas) == (20, 0.01, 35.0, (0.9, 0.999))
        assert cfg.data.gt_sampling.enabled and cfg.camera is None and cfg.fuser is None
    assert get_config("transfusion_l_paper").data.gt_sampling.fade_epochs == 5


def test_stage2_configs_are_openpcdet_bevfusion():
    for name in ("bevfusion_paper", "dgfusion_paper"):
        cfg = get_config(name)
        t = cfg.train
        assert (t.schedule, t.epochs, t.lr, t.warmup_steps, t.min_lr_ratio) == ("cosine", 6, 1e-4, 500, 1e-3)
        assert (t.weight_decay, t.grad_clip, t.momentum_range) == (0.01, 35.0, MOMS)
        assert cfg.data.augment.image_test_resize == 0.48 and not cfg.data.gt_sampling.enabled
    # BEVFusion's test-time resize of a 1600 x 900 camera to 704 x 256: x 0.48 -> 768 x 432, centred, bottom crop
    from dgfusion.data.augment import sample_image_augmentation

    params = sample_image_augmentation((1600, 900), (256, 704), cfg.data.augment, rng=None)
    assert params["resize_wh"] == (768, 432) and params["crop_xy"] == (32, 176)


def test_onecycle_lr_and_beta1_match_openpcdet_by_hand():
    # 100 steps, lr_max 1e-3, div 10, pct_start 0.4: the rise covers steps 0-39 (int(100 * 0.4) = 40).
    # cos(a, b, p) = b + (a - b) / 2 (1 + cos(pi p)).
    lrs, betas = _curve(get_config("transfusion_l_small").train, 100)
    low, high, end = 1e-4, 1e-3, 1e-4 / 1e4
    expected_lr = {
        0: low,                                  # p = 0 of the rise
        20: high - (high - low) / 2,             # p = 0.5: cos term 0 -> midpoint 5.5e-4
        40: high,                                # start of the fall, p = 0
        70: end + (high - end) / 2,              # p = 30 / 60 = 0.5
        90: end + (high - end) / 2 * (1 + math.cos(math.pi * 50 / 60)),  # 6.699e-5
    }  # fmt: skip
    for step, value in expected_lr.items():
        assert lrs[step] == pytest.approx(value, rel=1e-9), step
    assert lrs[20] == pytest.approx(5.5e-4) and lrs[90] == pytest.approx(6.6995e-5, rel=1e-4)
    expected_beta = {0: 0.9, 20: (0.9 + 0.8052631) / 2, 40: 0.8052631, 70: (0.9 + 0.8052631) / 2}
    for step, value in expected_beta.items():
        assert betas[step] == pytest.approx(value, rel=1e-9), step
    assert max(lrs) == pytest.approx(high) and lrs.index(max(lrs)) == 40
    assert min(betas) == pytest.approx(0.8052631) and betas[-1] > 0.899


def test_stage2_cosine_with_warmup_by_hand():
    cfg = get_config("dgfusion_paper").train
    lrs, betas = _curve(cfg, 2000)
    assert lrs[0] == pytest.approx(0.33e-4)
    assert lrs[250] == pytest.approx((0.33 + 0.67 * 0.5) * 1e-4)  # half-way up the linear warm-up
    assert lrs[500] == pytest.approx(1e-4)  # warm-up done, cosine at p = 0
    assert lrs[1250] == pytest.approx(1e-7 + (1e-4 - 1e-7) / 2)  # p = 750 / 1500 = 0.5
    assert lrs[-1] == pytest.approx(1e-7 + (1e-4 - 1e-7) / 2 * (1 + math.cos(math.pi * 1499 / 1500)))
    # beta1 cycles as in OpenPCDet's adam_cosineanneal: down over the first 800 steps (0.4), back up after
    assert betas[0] == pytest.approx(0.9) and betas[800] == pytest.approx(0.8052631)
    assert betas[400] == pytest.approx((0.9 + 0.8052631) / 2)


def test_schedule_state_resumes_and_loads_weights_only(tmp_path):
    cfg = get_config("transfusion_l_small").train
    model = torch.nn.Linear(2, 1)
    opt = build_optimizer(model, cfg)
    sched = build_scheduler(opt, cfg, 50)
    for _ in range(17):
        opt.step()
        sched.step()
    torch.save({"sched": sched.state_dict(), "opt": opt.state_dict()}, tmp_path / "s.pth")
    state = torch.load(tmp_path / "s.pth", weights_only=True)
    opt2 = build_optimizer(model, cfg)
    sched2 = build_scheduler(opt2, cfg, 50)
    opt2.load_state_dict(state["opt"])
    sched2.load_state_dict(state["sched"])
    for _ in range(5):
        opt.step(), sched.step(), opt2.step(), sched2.step()
        assert opt.param_groups[0]["lr"] == opt2.param_groups[0]["lr"]
        assert opt.param_groups[0]["betas"] == opt2.param_groups[0]["betas"]


def test_schedule_values_are_checked():
    from dgfusion.config import merge

    with pytest.raises(ValueError, match="train.pct_start"):
        merge(get_config("transfusion_l_small"), {"train": {"pct_start": 1.5}})
    with pytest.raises(ValueError, match="train.schedule"):
        merge(get_config("transfusion_l_small"), {"train": {"schedule": "linear"}})
