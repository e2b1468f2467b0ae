"""``--init-from``: weights of one detector's checkpoint start another, matched by name and shape."""

from __future__ import annotations

import pytest
import torch

from dgfusion.config import get_config
from dgfusion.engine import checkpoint as ckpt_io
from dgfusion.engine import init as init_mod
from dgfusion.engine.init import init_from, register_state_dict_reader
from dgfusion.models import BEVFusion, TransFusionL, build_detector
from dgfusion.models.dgfusion.detector import DGFusion

torch.set_num_threads(1)


def _model(name: str, seed: int):
    torch.manual_seed(seed)
    return build_detector(get_config(name))


def _save(model, path, name):
    """A checkpoint as ``fit`` writes it (only the entries init-from reads matter)."""
    ckpt_io.save_checkpoint({"format": ckpt_io.FORMAT, "config_name": name, "model": model.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    model = _model("transfusion_l_small", seed=1)
    with torch.no_grad():  # BatchNorm statistics as after training, so that buffers are checked too
        for name, buf in model.named_buffers():
            if buf.is_floating_point():
                buf.add_(torch.rand_like(buf))
    return model, _save(model, tmp_path_factory.mktemp("ckpt") / "stage1.pth", "transfusion_l_small")


def test_builders_give_the_three_detectors_with_shared_names():
    lidar_only, bev, dg = (_model(n, 0) for n in ("transfusion_l_small", "bevfusion_small", "dgfusion_small"))
    assert type(lidar_only) is TransFusionL and type(bev) is BEVFusion and type(dg) is DGFusion
    a, b, c = lidar_only.state_dict(), bev.state_dict(), dg.state_dict()
    # every TransFusion-L tensor is in BEVFusion, every BEVFusion tensor in DGFusion, same shapes
    assert all(k in b and b[k].shape == v.shape for k, v in a.items())
    assert all(k in c and c[k].shape == v.shape for k, v in b.items())
    assert {k.split(".")[0] for k in a} == {"lidar_encoder", "bev_backbone", "head"}


@pytest.mark.parametrize("target", ["bevfusion_small", "dgfusion_small"])
def test_stage2_from_transfusion_l_round_trips_every_shared_tensor(stage1, target):
    source, path = stage1
    model = _model(target, seed=2)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    report = init_from(model, path)
    src, got = source.state_dict(), model.state_dict()
    shared = set(src) & set(got)
    assert shared == set(src)  # TransFusion-L is entirely a part of both
    assert all(torch.equal(got[k], src[k]) for k in shared)
    assert all(torch.equal(got[k], fresh[k]) for k in set(got) - shared)  # the rest keeps its fresh weights
    assert sorted(report.loaded) == sorted(shared) and sorted(report.new) == sorted(set(got) - shared)
    assert report.unused == [] and report.mismatched == []
    modules = report.by_module()
    assert {m for m, c in modules.items() if c.loaded} == {"lidar_encoder", "bev_backbone", "head"}
    assert modules["camera_encoder"].loaded == 0 and modules["camera_encoder"].new > 0
    assert modules["fuser"].new == len([k for k in got if k.startswith("fuser.")])
    table = report.table()
    assert "lidar_encoder" in table and "camera_encoder" in table and str(path) in table


def test_dgfusion_from_bevfusion_keeps_every_bevfusion_tensor(tmp_path):
    bev = _model("bevfusion_small", seed=3)
    path = _save(bev, tmp_path / "bev.pth", "bevfusion_small")
    dg = _model("dgfusion_small", seed=4)
    report = init_from(dg, path)
    src, got = bev.state_dict(), dg.state_dict()
    assert all(torch.equal(got[k], v) for k, v in src.items())
    assert {k.split(".")[0] for k in report.new} >= {"ifg", "pgie", "igpe"}
    # and back: a DGFusion checkpoint into BEVFusion leaves DGFusion's own modules unused
    back = _model("bevfusion_small", seed=5)
    report = init_from(back, dg.state_dict())
    assert report.new == [] and {k.split(".")[0] for k in report.unused} >= {"ifg", "pgie", "igpe"}
    assert all(torch.equal(back.state_dict()[k], got[k]) for k in src)


def test_shape_mismatch_is_an_error_unless_allow_partial(stage1):
    source, _ = stage1
    state = dict(source.state_dict())
    key = next(k for k in state if k.startswith("head.") and state[k].ndim >= 2)
    state[key] = torch.zeros(*[s + 1 for s in state[key].shape])
    model = _model("bevfusion_small", seed=6)
    before = model.state_dict()[key].clone()
    with pytest.raises(ValueError, match="differ in shape.*allow-partial"):
        init_from(model, state)
    assert torch.equal(model.state_dict()[key], before)  # nothing was loaded
    report = init_from(model, state, allow_partial=True)
    assert [m.split(":")[0] for m in report.mismatched] == [key] and key not in report.loaded
    assert torch.equal(model.state_dict()[key], before)  # the mismatched one stays fresh
    other = next(k for k in state if k.startswith("lidar_encoder.") and state[k].is_floating_point())
    assert torch.equal(model.state_dict()[other], state[other])
    assert "shape mismatch" in report.table() and report.record()["modules"]["head"]["mismatched"] == 1


def test_nothing_matching_is_an_error():
    model = _model("transfusion_l_small", seed=0)
    with pytest.raises(ValueError, match="no tensor matches"):
        init_from(model, {"backbone.conv.weight": torch.zeros(3)})


def test_another_format_plugs_in_through_a_reader(stage1, tmp_path, monkeypatch):
    source, _ = stage1
    # a foreign naming: "model." prefixed, stored in a plain torch file
    foreign = {f"model.{k}": v for k, v in source.state_dict().items()}
    path = tmp_path / "foreign.pt"
    torch.save(foreign, path)
    monkeypatch.setattr(init_mod, "STATE_DICT_READERS", dict(init_mod.STATE_DICT_READERS))
    register_state_dict_reader("prefixed", lambda p, model: {k[len("model."):]: v for k, v in torch.load(p).items()})
    model = _model("dgfusion_small", seed=7)
    report = init_from(model, path, source_format="prefixed")
    assert all(torch.equal(model.state_dict()[k], v) for k, v in source.state_dict().items())
    assert len(report.loaded) == len(foreign)
    with pytest.raises(ValueError, match="unknown format 'nope'"):
        init_from(model, path, source_format="nope")
    with pytest.raises(TypeError, match="callable"):
        register_state_dict_reader("bad", 3)


def test_train_refuses_init_from_with_resume(tmp_path):
    from dgfusion.engine.train import train

    with pytest.raises(ValueError, match="--init-from.*--resume"):
        train(get_config("bevfusion_small"), tmp_path, tmp_path / "work", resume=True, init_from=tmp_path / "x.pth")
