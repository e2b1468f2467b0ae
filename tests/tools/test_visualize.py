"""The picture functions write valid PNGs; the geometry behind them is checked by hand."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dgfusion.conventions import BevGrid
from dgfusion.tools.visualize import (
    box_corners_3d,
    box_corners_bev,
    draw_bev,
    draw_cameras,
    draw_curves,
    draw_pairs,
    pair_segments,
    project_to_image,
    read_log,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(path, min_size=(200, 200)):
    from PIL import Image

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        assert img.size[0] >= min_size[0] and img.size[1] >= min_size[1]
        assert np.asarray(img.convert("L")).std() > 0  # something was drawn


def test_box_corners_by_hand():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2, 0, 0]])
    # Heading +y: the front-left corner is centre + 2 * (0, 1) + 1 * (-1, 0).
    np.testing.assert_allclose(box_corners_bev(box)[0, 0], [0.0, 4.0], atol=1e-12)
    corners = box_corners_3d(box)[0]
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners[:4, 2], 0.0)
    np.testing.assert_allclose(corners[4:, 2], 1.0)


def _camera(focal=100.0, cx=64.0, cy=48.0):
    """A camera at the LiDAR origin looking along +x (camera z = LiDAR x, camera x = -LiDAR y)."""
    k = np.array([[focal, 0, cx, 0], [0, focal, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    lidar2cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    return k @ lidar2cam


def test_projection_with_image_augmentation():
    l2i = _camera()
    # A point 10 m ahead, 1 m left, 0.5 m up: u = 64 - 100 * 1/10, v = 48 - 100 * 0.5/10.
    uv, depth = project_to_image(np.array([[10.0, 1.0, 0.5]]), l2i, np.eye(4))
    np.testing.assert_allclose(uv[0], [54.0, 43.0])
    assert depth[0] == pytest.approx(10.0)
    aug = np.eye(4)
    aug[:2, :2] *= 0.5
    aug[:2, 3] = (-3.0, 2.0)  # resize by 0.5, then shift
    uv, _ = project_to_image(np.array([[10.0, 1.0, 0.5]]), l2i, aug)
    np.testing.assert_allclose(uv[0], [54.0 * 0.5 - 3.0, 43.0 * 0.5 + 2.0])


def test_bev_and_cameras_pngs(tmp_path):
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(2000, 5, generator=gen) * torch.tensor([60.0, 60.0, 4.0, 1.0, 0.0]) - torch.tensor([30.0, 30.0, 2.0, 0, 0])
    gt = torch.tensor([[10.0, 0.0, 0.0, 4.5, 2.0, 1.6, 0.3, 0, 0], [-5.0, 8.0, 0.0, 0.8, 0.8, 1.7, 0.0, 0, 0]])
    labels = torch.tensor([0, 8])
    pred = gt + torch.tensor([0.3, 0.2, 0, 0, 0, 0, 0.05, 0, 0])
    scores = torch.tensor([0.9, 0.2])
    bev = draw_bev(tmp_path / "bev.png", points, gt, labels, pred, scores, labels, extent=(-30, -30, 30, 30))
    _assert_png(bev)
    images = torch.randn(6, 3, 96, 128, generator=gen)
    l2i = torch.from_numpy(np.stack([_camera()] * 6))
    aug = torch.eye(4).expand(6, 4, 4)
    cams = draw_cameras(tmp_path / "cams.png", images, l2i, aug, gt, labels, pred, scores, labels)
    _assert_png(cams)


def test_pairs_png_and_segments(tmp_path):
    matches = SimpleNamespace(
        eip=torch.tensor([[0, 1]]),
        c_hip=torch.tensor([[0, 0]]),  # [camera, lidar]
        l_hip=torch.tensor([[1, 1]]),
        lidar_centres=torch.tensor([[0.0, 0.0], [10.0, 5.0]]),
        camera_centres=torch.tensor([[-8.0, 3.0], [0.5, 0.2]]),
    )
    seg = pair_segments(matches)
    np.testing.assert_allclose(seg["eip"][0][0], [0.0, 0.0])
    np.testing.assert_allclose(seg["eip"][0][1], [0.5, 0.2])
    np.testing.assert_allclose(seg["c_hip"][0][1], [-8.0, 3.0])  # camera 0 to lidar 0
    np.testing.assert_allclose(seg["l_hip"][0][0], [10.0, 5.0])
    grid = BevGrid(-16.0, -16.0, 16.0, 16.0, 1.0)
    path = draw_pairs(tmp_path / "pairs.png", matches, grid, torch.randn(8, 32, 32), torch.randn(4, 32, 32))
    _assert_png(path)


def test_curves_png(tmp_path):
    work = tmp_path / "run"
    work.mkdir()
    lines = [{"kind": "step", "step": s, "epoch": 1, "lr": 1e-4 * s, "loss": 5.0 / s,
              "losses": {"loss_heatmap": 3.0 / s, "loss_bbox": 2.0 / s}} for s in range(1, 11)]
    lines.insert(5, {"kind": "epoch", "epoch": 1, "step": 5, "loss": 1.0})
    (work / "log.jsonl").write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    assert [r["step"] for r in read_log(work)] == list(range(1, 11))
    _assert_png(draw_curves(tmp_path / "curves.png", {"a": work, "b": work / "log.jsonl"}))
    with pytest.raises(FileNotFoundError, match="no training log"):
        read_log(tmp_path / "missing")


def test_command_draws_curves_of_work_dirs(tmp_path, capsys):
    from dgfusion.cli import main

    work = tmp_path / "run"
    work.mkdir()
    (work / "log.jsonl").write_text("\n".join(json.dumps({"kind": "step", "step": s, "lr": 1e-4, "loss": 1.0 / s})
                                              for s in range(1, 6)))
    assert main(["visualize", "--work-dir", str(work), "--out", str(tmp_path / "pics")]) == 0
    assert capsys.readouterr().out.strip().endswith("curves.png")
    _assert_png(tmp_path / "pics" / "curves.png")
    assert main(["visualize", "--out", str(tmp_path / "none")]) == 2  # nothing asked: a one-line error


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from dgfusion.config import get_config
    from dgfusion.data.synthetic import make_dataset

    h, w = get_config("dgfusion_small").data.image_size
    return make_dataset(tmp_path_factory.mktemp("vis"), scenes=2, samples_per_scene=2, seed=4, objects_per_scene=20,
                        image_size=(int(round(1.5 * h)), w), azimuth_steps=540, sweep_azimuth_steps=180)


def test_sample_pictures_with_overridden_dgfusion_thresholds(tiny_root, tmp_path, monkeypatch):
    """``--gamma``/``--eta`` reach the model: eta 0 pairs every LiDAR instance (IoU >= 0 always
    holds), eta 1 pairs none (only identical boxes reach IoU 1); the baseline has no thresholds to override."""
    import dgfusion.tools.visualize as visualize
    from dgfusion.cli import main

    drawn = []
    real = visualize.draw_pairs
    monkeypatch.setattr(visualize, "draw_pairs", lambda path, matches, *a: drawn.append(matches) or real(path, matches, *a))
    torch.manual_seed(0)
    for eta in ("0", "1"):
        out = tmp_path / f"eta{eta}"
        args = ["visualize", "dgfusion_small", "--data-root", str(tiny_root), "--gamma", "0", "--eta", eta, "--out", str(out)]
        assert main(args) == 0
        assert (out / "pairs.png").read_bytes()[:4] == b"\x89PNG"
    assert len(drawn[0].lidar_scores) > 0 and len(drawn[0].eip) > 0
    assert len(drawn[1].eip) == len(drawn[1].c_hip) == len(drawn[1].l_hip) == 0
    assert main(["visualize", "bevfusion_small", "--data-root", str(tiny_root), "--eta", "0.3", "--out", str(tmp_path)]) == 2


def test_log_lines_that_are_not_records_are_named(tmp_path):
    log = tmp_path / "log.jsonl"
    good = json.dumps({"kind": "step", "step": 1, "loss": 1.0})
    for bad in ("[1, 2]", '"text"', json.dumps({"kind": "step", "step": 2}), json.dumps({"step": 2, "loss": 1, "losses": 3})):
        log.write_text(f"{good}\n{bad}\n")
        with pytest.raises(ValueError, match=r"log\.jsonl line 2 "):
            read_log(log)


@pytest.mark.parametrize("option", [["--score-threshold", "nan"], ["--score-threshold", "-1"], ["--score-threshold", "2"],
                                    ["--gamma", "-0.1"], ["--eta", "1.5"], ["--index", "99"], ["--index", "-1"],
                                    ["--device", "cuda"]])
def test_sample_options_out_of_range_are_one_line(option, tiny_root, tmp_path, capsys, monkeypatch):
    from dgfusion.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    rc = main(["visualize", "dgfusion_small", "--data-root", str(tiny_root), "--out", str(tmp_path), *option])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert option[0].lstrip("-") in err or "CUDA is not available" in err
    assert not list(tmp_path.glob("*.png"))
