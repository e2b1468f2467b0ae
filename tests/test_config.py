"""The strict typed-config loader and the named configs."""

from __future__ import annotations

import pytest

from dgfusion.config import DetectorConfig, from_dict, load_config, merge, save_config, to_dict
from dgfusion.configs import NAMED_CONFIGS, get_config


@pytest.mark.parametrize("name", sorted(NAMED_CONFIGS))
def test_named_configs_round_trip_through_yaml(name, tmp_path):
    cfg = get_config(name)
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg
    assert (cfg.dgfusion is None) == name.startswith("bevfusion")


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
