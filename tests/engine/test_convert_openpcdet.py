"""``convert-checkpoint --from openpcdet``: every key of OpenPCDet's BEVFusion / TransFusion-L maps onto
``bevfusion_paper``, and the converted weights act as the source values do (checked by hand)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("spconv")

from dgfusion.cli import main as cli_main  # noqa: E402
from dgfusion.config import get_config  # noqa: E402
from dgfusion.engine.checkpoint import load_model_weights  # noqa: E402
from dgfusion.engine.convert import check_complete, convert_state_dict, read_openpcdet  # noqa: E402
from dgfusion.models import build_detector  # noqa: E402

from conftest import FIXTURES_DIR  # noqa: E402

FIXTURES = FIXTURES_DIR / "openpcdet"
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason="OpenPCDet fixtures absent")


def fixture_state_dict(name: str, spconv1: bool = False, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with the keys, shapes and dtypes OpenPCDet's model lists (spconv weights in the 1.x layout if asked)."""
    data = json.loads((FIXTURES / f"openpcdet_{name}_state_dict.json").read_text())
    sparse = data["meta"]["spconv_weight_keys"]
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape, dtype in data["state_dict"]:
        if spconv1 and key in sparse:
            shape = sparse[key]["spconv1_[k0,k1,k2,in,out]"]
        t = torch.randint(0, 5, shape, generator=g) if dtype == "int64" else torch.rand(shape, generator=g) + 0.5
        out[key] = t.to(getattr(torch, dtype))
    return out


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_detector(get_config("bevfusion_paper")).eval()


@pytest.fixture(scope="module")
def bevfusion():
    return fixture_state_dict("bevfusion", spconv1=True)


@pytest.fixture(scope="module")
def conversion(model, bevfusion):
    return convert_state_dict(bevfusion, model)


@pytest.fixture
def converted(model, conversion):
    """The conversion, loaded into the (shared) model again for each test."""
    model.load_state_dict(conversion.state_dict)
    return conversion


def test_every_bevfusion_key_maps_with_its_shape(model, bevfusion, converted):
    assert not converted.unmapped and not converted.not_loaded
    assert sorted(converted.dropped) == sorted(
        k for k in bevfusion if k == "global_step" or k.endswith("relative_position_index") or k.split(".")[-1] in ("frustum", "dx", "bx", "nx")
    )
    assert len(converted.mapped) + len(converted.dropped) == len(bevfusion) == 583
    assert len(set(converted.mapped.values())) == len(converted.mapped)  # one source per parameter
    ours = model.state_dict()
    for src, dst in converted.mapped.items():
        assert converted.state_dict[dst].shape == ours[dst].shape, src
    check_complete(converted, "x.pth", "bevfusion_paper")  # nothing missing: no error


def test_transfusion_l_maps_onto_the_lidar_parts(model):
    src = fixture_state_dict("transfusion_lidar")
    conv = convert_state_dict(src, model)
    assert not conv.unmapped and len(conv.mapped) == 306 and conv.dropped == ["global_step"]
    assert {k.split(".")[0] for k in conv.mapped.values()} == {"lidar_encoder", "bev_backbone", "head"}
    assert {k.split(".")[0] for k in conv.not_loaded} == {"camera_encoder", "fuser"}
    with pytest.raises(ValueError, match="keys of our model are not in the file: camera_encoder"):
        check_complete(conv, "tf.pth", "bevfusion_paper")


def test_a_conv_and_a_norm_act_as_the_source_values(model, bevfusion, converted):
    w = bevfusion["fuser.conv.0.weight"]  # (256, 336, 3, 3)
    x = torch.zeros(1, 336, 3, 3)
    x[0, 7, 1, 1] = 1.0
    out = model.fuser.conv(x)
    # out[p] = sum_k w[k] x[p + k - 1]: the delta at the centre shows the kernel flipped
    torch.testing.assert_close(out[0, :, 1, 1], w[:, 7, 1, 1])
    torch.testing.assert_close(out[0, :, 0, 0], w[:, 7, 2, 2])
    v = torch.randn(2, 256, 1, 1)
    m, var = bevfusion["fuser.conv.1.running_mean"], bevfusion["fuser.conv.1.running_var"]
    g, b = bevfusion["fuser.conv.1.weight"], bevfusion["fuser.conv.1.bias"]
    expected = (v.flatten(1) - m) / torch.sqrt(var + 1e-5) * g + b
    torch.testing.assert_close(model.fuser.norm(v).flatten(1), expected)


def test_the_heatmap_bias_comes_through(model, bevfusion, converted):
    out = model.head.heatmap_head[3](torch.zeros(1, 128, 4, 4))
    torch.testing.assert_close(out[0, :, 2, 2], bevfusion["dense_head.heatmap_head.1.bias"])


def test_spconv1_weights_are_rearranged(model, bevfusion, converted):
    import spconv.pytorch as spconv

    w1 = bevfusion["backbone_3d.conv_input.0.weight"]  # spconv 1.x [k, k, k, in, out] = (3, 3, 3, 5, 16)
    assert tuple(w1.shape) == (3, 3, 3, 5, 16)
    f = torch.randn(1, 5)
    x = spconv.SparseConvTensor(f, torch.tensor([[0, 5, 5, 5]], dtype=torch.int32), [9, 9, 9], 1)
    out = model.lidar_encoder.conv_input.conv(x).features  # one active site: only the kernel centre acts
    torch.testing.assert_close(out[0], f[0] @ w1[1, 1, 1], rtol=1e-5, atol=1e-5)


def test_camera_downsample_kernels_are_transposed(model, bevfusion, converted):
    """OpenPCDet downsamples the camera BEV map as (x, y), we as (y, x): same output, transposed."""
    w = bevfusion["vtransform.downsample.3.weight"]  # the stride-2 conv
    x = torch.randn(1, 80, 12, 12)
    theirs = F.conv2d(x, w, stride=2, padding=1)
    ours = model.camera_encoder.vtransform.downsample[3](x.transpose(-1, -2))
    torch.testing.assert_close(ours, theirs.transpose(-1, -2), rtol=1e-4, atol=1e-4)


def test_wrong_shape_names_file_and_key(model):
    bad = {"dense_head.class_encoding.weight": torch.zeros(128, 11, 1)}
    with pytest.raises(ValueError, match=r"bad\.pth: key 'dense_head.class_encoding.weight' has shape \(128, 11, 1\)"):
        convert_state_dict(bad, model, where="checkpoint bad.pth")


def test_bad_files_name_the_file(tmp_path):
    good = {"model_state": {"dense_head.class_encoding.bias": torch.zeros(128)}, "epoch": 3}
    path = tmp_path / "ok.pth"
    torch.save(good, path)
    assert set(read_openpcdet(path)) == {"dense_head.class_encoding.bias"}
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="truncated.pth: not a readable torch checkpoint"):
        read_openpcdet(truncated)
    other = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="resnet.pth: not an OpenPCDet TransFusion-L / BEVFusion model"):
        read_openpcdet(other)
    pickled = tmp_path / "object.pkl"
    pickled.write_bytes(pickle.dumps({"infos": [Path("a")]}))  # a pickle, but of objects weights_only refuses
    with pytest.raises(ValueError, match="object.pkl: not a readable torch checkpoint"):
        read_openpcdet(pickled)
    with pytest.raises(ValueError, match="no state dict of tensors"):
        torch.save({"model_state": {"x": 1}}, tmp_path / "plain.pth")
        read_openpcdet(tmp_path / "plain.pth")


def test_cli_partial_conversion_writes_a_loadable_checkpoint(tmp_path, model, capsys):
    src = fixture_state_dict("transfusion_lidar", spconv1=True, seed=1)
    torch.save({"model_state": src, "epoch": 20}, tmp_path / "tf.pth")
    out = tmp_path / "ours.pth"
    argv = ["convert-checkpoint", "--from", "openpcdet", str(tmp_path / "tf.pth"), str(out), "--config", "bevfusion_paper"]
    assert cli_main(argv) == 2
    assert "camera_encoder" in capsys.readouterr().err and not out.exists()
    assert cli_main(argv + ["--allow-partial"]) == 0
    text = capsys.readouterr().out
    assert "converted 306 of 307 keys" in text and "dropped 1 keys" in text and "left at initial values" in text
    load_model_weights(model, out, "bevfusion_paper")
    torch.testing.assert_close(model.head.heatmap_head[3].bias, src["dense_head.heatmap_head.1.bias"])


def test_transfusion_l_paper_takes_the_whole_transfusion_l_file(tmp_path):
    """``--config transfusion_l_paper``: all 307 keys accounted for, nothing of ours missing; and
    ``train --init-from FILE --init-format openpcdet`` loads the same tensors."""
    from dgfusion.engine.init import init_from

    torch.manual_seed(0)
    tfl = build_detector(get_config("transfusion_l_paper"))
    src = fixture_state_dict("transfusion_lidar", spconv1=True, seed=3)
    conv = convert_state_dict(src, tfl)
    assert not conv.unmapped and not conv.not_loaded and conv.dropped == ["global_step"]
    check_complete(conv, "tf.pth", "transfusion_l_paper")
    path = tmp_path / "cbgs_transfusion_lidar.pth"
    torch.save({"model_state": src, "epoch": 20}, path)
    report = init_from(tfl, path, source_format="openpcdet")
    assert not report.new and not report.mismatched and len(report.loaded) == len(tfl.state_dict())
    state = tfl.state_dict()
    for key, value in conv.state_dict.items():
        assert torch.equal(state[key], value), key
