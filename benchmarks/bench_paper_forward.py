"""Latency of one eval forward of ``bevfusion_paper`` (OpenPCDet's BEVFusion, 6 x 256 x 704 images) on the CPU.

Input: the real nuScenes LiDAR sweep of ``../shared/fixtures/nuscenes_demo`` when present
(34,688 points; else 35,000 random points), voxelised as the config says, six random
images with six pinhole cameras 60 degrees apart. Prints the minimum over ``--repeats``
forwards (after one warm-up) and the per-stage minimum of the last run. Times on a shared
machine are noisy: take the minimum of several runs.

Run: ``OMP_NUM_THREADS=2 python benchmarks/bench_paper_forward.py [--repeats 2] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "nuscenes_demo"


def lidar_points() -> np.ndarray:
    files = sorted(FIXTURE.glob("*LIDAR_TOP*.pcd.bin")) if FIXTURE.is_dir() else []
    if files:
        pts = np.fromfile(files[0], dtype=np.float32).reshape(-1, 5).copy()
        pts[:, 4] = 0.0  # ring index -> time lag of a single sweep
        return pts
    rng = np.random.default_rng(0)
    return np.concatenate((rng.uniform(-50, 50, (35000, 2)), rng.uniform(-3, 2, (35000, 1)), rng.uniform(0, 1, (35000, 2))), 1).astype(np.float32)


def cameras(h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    l2c, k = [], []
    for i in range(6):
        yaw = i * np.pi / 3
        m = np.eye(4)
        m[:3, :3] = [[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]]
        l2c.append(m)
        km = np.eye(4)
        km[:3, :3] = [[0.55 * w, 0, w / 2], [0, 0.55 * w, h / 2], [0, 0, 1]]
        k.append(km)
    return torch.tensor(np.stack(l2c), dtype=torch.float32)[None], torch.tensor(np.stack(k), dtype=torch.float32)[None]


def batch_for(cfg):
    from dgfusion import ops
    from dgfusion.structures import Batch

    pts = lidar_points()
    v = cfg.voxel
    voxels, coords, num = ops.voxelize(pts, v.voxel_size, v.point_cloud_range, v.max_points_per_voxel, v.max_voxels_eval)
    coords = np.concatenate((np.zeros((len(coords), 1), np.int32), coords), 1)
    h, w = cfg.data.image_size
    l2c, k = cameras(h, w)
    return Batch(
        points=[torch.from_numpy(pts)], voxels=torch.from_numpy(voxels), voxel_coords=torch.from_numpy(coords),
        voxel_num_points=torch.from_numpy(num), images=torch.randn(1, 6, 3, h, w), camera_intrinsics=k,
        camera2lidar=torch.linalg.inv(l2c), lidar2image=k @ l2c, img_aug_matrix=torch.eye(4).expand(1, 6, 4, 4).clone(),
        lidar_aug_matrix=torch.eye(4)[None], gt_boxes=[torch.zeros(0, 9)], gt_labels=[torch.zeros(0, dtype=torch.long)],
        metas=[{}],
    )  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="bevfusion_paper")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    from dgfusion import ops
    from dgfusion.config import get_config
    from dgfusion.models import build_detector

    torch.set_num_threads(args.threads)
    ops.set_num_threads(args.threads)
    cfg = get_config(args.config)
    model = build_detector(cfg.model).eval()
    batch = batch_for(cfg)
    stages: dict[str, float] = {}

    def timed(name, fn, *a):
        t = time.perf_counter()
        out = fn(*a)
        stages[name] = min(stages.get(name, float("inf")), time.perf_counter() - t)
        return out

    totals = []
    with torch.no_grad():
        for i in range(args.repeats + 1):
            t = time.perf_counter()
            lidar = timed("lidar encoder", model.extract_lidar, batch)
            camera = timed("camera encoder", model.extract_camera, batch)
            fused = timed("fuser", model.fuse, lidar, camera)
            preds = timed("BEV backbone + head", lambda x: model.head(model.bev_backbone(x)), fused)
            timed("decode", model.head.decode, preds)
            if i:  # the first run warms up
                totals.append(time.perf_counter() - t)
    result = {"config": args.config, "voxels": int(batch.voxels.shape[0]), "threads": args.threads, "forward_s": min(totals),
              **{f"{k}_s": round(v, 3) for k, v in stages.items()}}  # fmt: skip
    print(f"{args.config}: one forward {min(totals):.2f} s (min of {args.repeats}, {args.threads} threads, {result['voxels']} voxels)")
    for k, v in stages.items():
        print(f"  {k:22s} {v:.3f} s")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
