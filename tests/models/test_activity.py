"""Instance-module activity: non-empty rates and mean sizes of the EIP / C-HIP / L-HIP."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from dgfusion.models.dgfusion.activity import InstanceActivity, has_instance_modules


def _matches(eip: int, c_hip: int, l_hip: int, lidar: int = 5, camera: int = 4):
    rows = lambda n: torch.zeros((n, 2), dtype=torch.int64)  # noqa: E731
    return SimpleNamespace(eip=rows(eip), c_hip=rows(c_hip), l_hip=rows(l_hip),
                           lidar_centres=torch.zeros(lidar, 2), camera_centres=torch.zeros(camera, 2))  # fmt: skip


def test_rates_and_means_by_hand():
    activity = InstanceActivity()
    activity.update([_matches(2, 0, 1), _matches(0, 0, 3)])  # one forward, 2 samples
    activity.update([_matches(1, 4, 0, lidar=1, camera=0)])  # another forward
    s = activity.summary()
    assert s["samples"] == 3
    assert s["eip_nonempty"] == pytest.approx(2 / 3) and s["eip_mean"] == pytest.approx(1.0)
    assert s["c_hip_nonempty"] == pytest.approx(1 / 3) and s["c_hip_mean"] == pytest.approx(4 / 3)
    assert s["l_hip_nonempty"] == pytest.approx(2 / 3) and s["l_hip_mean"] == pytest.approx(4 / 3)
    assert s["lidar_instances"] == pytest.approx(11 / 3) and s["camera_instances"] == pytest.approx(8 / 3)
    other = InstanceActivity()
    other.update([_matches(0, 0, 0)])
    activity.add(other)
    assert activity.summary()["eip_nonempty"] == pytest.approx(2 / 4)
    assert "EIP non-empty in 50%" in activity.format()
    assert InstanceActivity().summary() == {} and "no sample" in InstanceActivity().format()


def test_only_dgfusion_with_instance_match_counts():
    from dgfusion.config import get_config
    from dgfusion.models import build_detector

    assert has_instance_modules(build_detector(get_config("dgfusion_small")))
    assert not has_instance_modules(build_detector(get_config("transfusion_l_small")))
