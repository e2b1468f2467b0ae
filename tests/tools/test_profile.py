"""The latency profile: every component timed with a positive median, stages restored afterwards."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from dgfusion.config import get_config, merge
from dgfusion.structures import Sample
from dgfusion.tools.profile import TOP_STAGES, StageTimer, profile_model, profile_pair, to_markdown


def _tiny_config():
    """``dgfusion_small`` on a 32 x 32 m grid with 32 x 88 images, to keep the test short."""
    r = 12.8
    return merge(get_config("dgfusion_small"), {
        "voxel": {"point_cloud_range": [-r, -r, -5.0, r, r, 3.0]},
        "camera": {"xbound": [-r, r, 0.8], "ybound": [-r, r, 0.8], "depth_bins": [1.0, 20.0, 1.0]},
        "data": {"image_size": [32, 88]},
        "head": {"num_proposals": 16},
        "dgfusion": {"gamma": 0.0},  # untrained weights: let every proposal through so IFG..IGPE all work
    })


def _sample(cfg, seed: int = 0) -> Sample:
    """A random sample on the config's grid: points all around, six cameras looking along +x."""
    from dgfusion.ops import voxelize

    gen = torch.Generator().manual_seed(seed)
    span = torch.tensor([30.0, 30.0, 5.0, 1.0, 0.0])
    points = torch.rand(3000, 5, generator=gen) * span - torch.tensor([15.0, 15.0, 3.0, 0.0, 0.0])
    v = cfg.voxel
    voxels, coords, num = voxelize(points, v.voxel_size, v.point_cloud_range, v.max_points_per_voxel, v.max_voxels_eval)
    h, w = cfg.data.image_size
    k = torch.tensor([[w / 2.0, 0, w / 2.0, 0], [0, w / 2.0, h / 2.0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    cam2lidar = torch.tensor([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    six = lambda m: m.expand(6, 4, 4).clone()  # noqa: E731
    return Sample(
        points=points, voxels=voxels, voxel_coords=coords, voxel_num_points=num,
        images=torch.randn(6, 3, h, w, generator=gen), camera_intrinsics=six(k), camera2lidar=six(cam2lidar),
        lidar2image=six(k @ torch.linalg.inv(cam2lidar)), img_aug_matrix=six(torch.eye(4)), lidar_aug_matrix=torch.eye(4),
        gt_boxes=torch.zeros(0, 9), gt_labels=torch.zeros(0, dtype=torch.int64), meta={"token": "random"},
    )


def test_pair_profile_has_every_component():
    torch.manual_seed(0)
    cfg = _tiny_config()
    result = profile_pair(cfg, [_sample(cfg)], repeats=2, warmup=1, data_repeats=1)
    dg, base = result["models"]["dgfusion"], result["models"]["baseline"]
    expected_base = {"lidar_encoder", "camera_encoder", "fuser", "bev_backbone", "head", "decode", "enhance_rest"}
    assert set(base["stages_ms"]) == expected_base
    instance = {"ifg", "dipm", "pgie", "igpe", "ifg_context", "ifg_heads", "ifg_decode", "ifg_rest"}
    assert set(dg["stages_ms"]) == expected_base | instance
    for name, ms in dg["stages_ms"].items():
        if name not in ("enhance_rest", "ifg_rest"):
            assert ms > 0, name
    assert dg["counts"]["LiDAR instances"] > 0 and dg["counts"]["camera instances"] > 0
    # The stages are disjoint parts of the forward: they cannot sum to more than it (timed in
    # the same runs); the whole forward of the ratio is timed without the timers.
    assert sum(dg["stages_ms"][k] for k in TOP_STAGES) <= dg["timed_total_ms"] * 1.05
    assert dg["total_ms"] > 0 and base["total_ms"] > 0
    assert result["ratio"] == dg["total_ms"] / base["total_ms"] > 0
    assert result["data"]["voxelisation_ms"] > 0 and result["data"]["num_points"] == 3000
    text = to_markdown(result)
    assert "Instance Match Modules - DIPM" in text and "DGFusion / baseline" in text


class _Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.inner = nn.Linear(4, 4)

    def step(self, x):
        return x * 2

    def forward(self, x):
        return self.inner(self.step(x))


def test_timer_wraps_and_restores():
    toy = _Toy()
    timer = StageTimer(lambda: None)
    timer.wrap(toy, "step", "step")
    timer.hook(toy.inner, "inner")
    toy(torch.ones(2, 4))
    toy(torch.ones(2, 4))
    times = timer.take()
    assert set(times) == {"step", "inner"} and all(t > 0 for t in times.values())
    timer.restore()
    assert "step" not in vars(toy) and not toy.inner._forward_hooks and not toy.inner._forward_pre_hooks
    toy(torch.ones(2, 4))
    assert timer.take() == {}


def test_profile_model_rejects_bad_counts():
    with pytest.raises(ValueError, match="repeats"):
        profile_model(_Toy(), None, repeats=0)


def test_checkpoint_of_either_model_loads_into_both(tmp_path):
    from dgfusion.engine.checkpoint import save_checkpoint
    from dgfusion.models import build_detector
    from dgfusion.tools.profile import _build_pair, baseline_config

    torch.manual_seed(1)
    dg_cfg = _tiny_config()
    base_cfg = baseline_config(dg_cfg)
    trained = build_detector(base_cfg)
    path = save_checkpoint({"model": trained.state_dict(), "config_name": base_cfg.name}, tmp_path / "base.pth")
    models = _build_pair(dg_cfg, base_cfg, path)
    for key, value in trained.state_dict().items():
        assert torch.equal(models["baseline"].state_dict()[key], value), key
        assert torch.equal(models["dgfusion"].state_dict()[key], value), key  # shared weights
    bad = save_checkpoint({"model": {"head.nonsense": torch.zeros(1)}}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="does not match"):
        _build_pair(dg_cfg, base_cfg, bad)


def test_index_outside_the_dataset_is_named():
    cfg = _tiny_config()
    for index in (1, -1):
        with pytest.raises(ValueError, match=rf"--index {index} out of range \(the dataset has 1 samples\)"):
            profile_pair(cfg, [_sample(cfg)], index=index)


@pytest.mark.parametrize("option, message", [(["--threads", "-2"], "--threads must be >= 1"), (["--threads", "0"], "--threads"),
                                             (["--gamma", "-1"], "gamma"), (["--gamma", "nan"], "gamma"),
                                             (["--device", "cuda"], "CUDA is not available")])
def test_command_options_are_checked_first(option, message, capsys, monkeypatch):
    """Each fails before the (synthetic) dataset is made or a model is built."""
    from dgfusion.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    threads = torch.get_num_threads()
    assert main(["profile", "dgfusion_small", *option]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and "Traceback" not in captured.err
    assert "synthetic dataset" not in captured.out
    assert torch.get_num_threads() == threads


def test_threads_option_sets_torch_and_the_rust_kernels(monkeypatch, capsys):
    import dgfusion.tools.profile as profile
    from dgfusion import ops
    from dgfusion.cli import main

    seen = {}

    def stop(*args, **kwargs):  # after the options took effect, before any data is made
        seen.update(torch=torch.get_num_threads(), kernels=ops.get_num_threads())
        raise ValueError("stopped here")

    monkeypatch.setattr(profile, "_dataset_for", stop)
    before = (torch.get_num_threads(), ops.get_num_threads())
    try:
        assert main(["profile", "dgfusion_small", "--threads", "1"]) == 2
    finally:
        torch.set_num_threads(before[0])
        ops.set_num_threads(before[1])
    assert seen == {"torch": 1, "kernels": 1} and "stopped here" in capsys.readouterr().err
