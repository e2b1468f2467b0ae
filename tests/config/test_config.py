"""The strict typed-config loader and the named configs."""

from __future__ import annotations

import pytest

from dgfusion.config import NAMED_CONFIGS, DetectorConfig, from_dict, get_config, load_config, merge, save_config, to_dict


@pytest.mark.parametrize("name", sorted(NAMED_CONFIGS))
def test_named_configs_round_trip_through_yaml(name, tmp_path):
    cfg = get_config(name)
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg
    assert (cfg.dgfusion is None) == (not name.startswith("dgfusion"))
    assert (cfg.camera is None) == name.startswith("transfusion_l")


def test_unknown_key_is_named():
    with pytest.raises(ValueError, match=r"unknown key 'head\.num_propsals'"):
        from_dict(DetectorConfig, {"head": {"num_propsals": 10}})


def test_wrong_type_is_named():
    with pytest.raises(ValueError, match=r"train\.lr expected a number"):
        from_dict(DetectorConfig, {"train": {"lr": "fast"}})
    with pytest.raises(ValueError, match=r"train\.epochs expected an integer"):
        from_dict(DetectorConfig, {"train": {"epochs": 1.5}})
    with pytest.raises(ValueError, match=r"lidar\.type must be one of"):
        from_dict(DetectorConfig, {"lidar": {"type": "lasers"}})
    with pytest.raises(ValueError, match=r"voxel\.voxel_size expected 3 values"):
        from_dict(DetectorConfig, {"voxel": {"voxel_size": [0.1, 0.1]}})


def test_yaml_base_and_override(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("base: dgfusion_small\ndgfusion:\n  gamma: 0.3\n  grouping: collision\ntrain:\n  epochs: 3\n")
    cfg = load_config(path)
    ref = get_config("dgfusion_small")
    assert cfg.dgfusion.gamma == 0.3 and cfg.dgfusion.grouping == "collision"
    assert cfg.train.epochs == 3
    assert cfg.dgfusion.eta == ref.dgfusion.eta and cfg.head == ref.head


def test_merge_keeps_untouched_values():
    base = get_config("bevfusion_small")
    cfg = merge(base, {"train": {"lr": 2e-4}})
    assert cfg.train.lr == 2e-4
    assert to_dict(cfg) | {"train": to_dict(base)["train"]} == to_dict(base)


def test_missing_config_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ValueError, match="unknown name"):
        get_config("bevfusion_huge")


@pytest.mark.parametrize("override, message", [
    ({"camera": {"backbone": "resnet9000"}}, r"camera\.backbone: unknown timm backbone 'resnet9000'; closest: resnet"),
    ({"fuser": {"out_channels": 0}}, r"fuser\.out_channels must be >= 1, got 0"),
    ({"data": {"image_size": [0, 0]}}, r"data\.image_size must be >= 1, got \(0, 0\)"),
    ({"head": {"nms_kernel_size": 0}}, r"head\.nms_kernel_size must be odd and >= 1 .*got 0"),
    ({"head": {"nms_kernel_size": 2}}, r"head\.nms_kernel_size"),
    ({"head": {"num_heads": 0}}, r"head\.num_heads must be >= 1"),
    ({"lidar": {"pfn_channels": 0}}, r"lidar\.pfn_channels must be >= 1"),
    ({"camera": {"feature_stride": 0}}, r"camera\.feature_stride must be >= 1"),
    ({"backbone": {"num_filters": [0, 64]}}, r"backbone\.num_filters must be >= 1, got \(0, 64\)"),
    ({"train": {"warmup_steps": -5}}, r"train\.warmup_steps must be >= 0, got -5"),
    ({"train": {"batch_size": 0}}, r"train\.batch_size must be >= 1, got 0"),
    ({"train": {"max_steps": 0}}, r"train\.max_steps must be >= 1, got 0"),
    ({"data": {"num_workers": -1}}, r"data\.num_workers must be >= 0, got -1"),
])  # fmt: skip
def test_values_that_would_crash_the_model_are_named(override, message, tmp_path):
    import yaml

    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump({"base": "bevfusion_small", **override}))
    with pytest.raises(ValueError, match=message):
        load_config(path)


def test_backbone_kwargs_that_do_not_fit_are_named():
    from dgfusion.models.camera.backbone import ImageBackbone

    with pytest.raises(ValueError, match=r"camera\.backbone_kwargs \{'foo': 1\} do not fit backbone 'resnet10t'"):
        ImageBackbone("resnet10t", (2, 3, 4), (64, 176), kwargs={"foo": 1})
    with pytest.raises(ValueError, match=r"camera\.out_indices \(9,\)"):
        ImageBackbone("resnet10t", (9,), (64, 176))


def test_old_import_paths_give_the_same_objects():
    """``dgfusion.configs`` and the old homes of what the config checks need re-export the new objects."""
    import dgfusion.config as package
    import dgfusion.configs as old_presets
    from dgfusion.config import detector, presets, schema
    from dgfusion.models import config as model_config
    from dgfusion.models.camera import swin
    from dgfusion.models.lidar import voxelnet

    for name in old_presets.__all__:
        assert getattr(old_presets, name) is getattr(package, name), name
    assert old_presets.get_config is presets.get_config and old_presets.load_config is presets.load_config
    assert package.DetectorConfig is detector.DetectorConfig and package.merge is schema.merge
    assert swin.OWN_BACKBONES is model_config.OWN_BACKBONES and swin.SwinSpec is model_config.SwinSpec
    assert voxelnet.compressed_height is model_config.compressed_height


def _dgfusion_imports(path) -> set[str]:
    """Every ``dgfusion...`` module a source file imports, function-level imports included."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m == "dgfusion" or m.startswith("dgfusion.")}


def test_config_imports_flow_one_way():
    """The schema and the stage configs import only low layers; the models never the detector config.

    Not even ``dgfusion.config.schema`` for a stage config: importing it runs the package's
    ``__init__``, which imports the detector config and so the stage config itself."""
    from pathlib import Path

    import dgfusion

    root = Path(dgfusion.__file__).parent
    low = {"dgfusion.checks", "dgfusion.conventions"}
    assert _dgfusion_imports(root / "config" / "schema.py") <= low
    stage_configs = [p for p in root.rglob("config.py") if p.parent != root / "config"]
    assert len(stage_configs) >= 4
    for path in stage_configs:
        for module in _dgfusion_imports(path):
            is_stage_config = module.endswith(".config") and module != "dgfusion.config"
            assert module in low or is_stage_config, (path, module)
    for path in (root / "models").rglob("*.py"):
        upward = [m for m in _dgfusion_imports(path) if m in ("dgfusion.config", "dgfusion.configs") or m.startswith("dgfusion.config.")]
        assert not upward, (path, upward)
