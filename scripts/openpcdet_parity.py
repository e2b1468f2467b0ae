#!/usr/bin/env python
"""Forward parity of our ``bevfusion_paper`` parts with OpenPCDet's own TransFusion-L / BEVFusion code.

A development aid, not a test dependency. It builds OpenPCDet's models on the CPU
with ``../shared/tools/openpcdet_models.py`` (OpenPCDet tree at commit 8cacccec in
``$OPCDET_ROOT/src``, easydict in ``$OPCDET_ROOT/pydeps``), gives their BatchNorm
layers random running statistics, converts their weights with
:func:`dgfusion.engine.convert.convert_state_dict` and compares, on the same inputs:

1. ``3d``: MeanVFE + VoxelResBackBone8x + HeightCompression on random voxels (TransFusion-L);
2. ``bev+head``: BaseBEVBackbone + TransFusionHead raw outputs on a random BEV map
   (TransFusion-L; heatmap, centre, height, dim, rot, vel, query indices);
3. ``decode``: the decoded boxes of OpenPCDet's ``get_bboxes`` vs our ``decode``;
4. ``camera``: Swin-T + GeneralizedLSSFPN on random images, DepthLSS frustum features
   with LiDAR depth images and geometry, the pooled and downsampled camera BEV map
   (OpenPCDet's CUDA-only ``bev_pool`` replaced by a torch sum per cell with its
   output layout), then ConvFuser, and BEVFusion's BEV backbone + head on its fused map.

Prints max abs / max rel (``|a - b| / max(|b|)``) differences per part; ``--json``
writes them. Skips (exit 0) when no OpenPCDet tree is given.

Run: ``OPCDET_ROOT=DIR python scripts/openpcdet_parity.py [--skip-camera] [--json FILE]``, with DIR
made by ``git archive --prefix=src/ 8cacccec...`` of an OpenPCDet clone (untarred in DIR) and
``pip install --target DIR/pydeps easydict`` (not a dependency of this project).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time

import numpy as np
import torch

TOOL = os.environ.get("OPCDET_TOOL", os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "tools", "openpcdet_models.py"))


def load_tool(path: str):
    spec = importlib.util.spec_from_file_location("openpcdet_models", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.setup_imports()
    return mod


def randomise_norms(model: torch.nn.Module, seed: int) -> None:
    """Random BN running statistics and affine parameters, so that norms are not near-identities."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) * 0.5 + 0.75)
            m.weight.data.copy_(torch.rand(n, generator=g) * 0.5 + 0.75)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)


def diff(ours: torch.Tensor, theirs: torch.Tensor) -> dict[str, float]:
    ours, theirs = ours.detach().double(), theirs.detach().double()
    if ours.shape != theirs.shape:
        raise AssertionError(f"shapes differ: ours {tuple(ours.shape)}, OpenPCDet {tuple(theirs.shape)}")
    abs_ = (ours - theirs).abs().max().item() if ours.numel() else 0.0
    scale = theirs.abs().max().item() if theirs.numel() else 1.0
    return {"max_abs": abs_, "max_rel": abs_ / max(scale, 1e-12)}


def torch_bev_pool(feats, coords, b, d, h, w):
    """OpenPCDet's ``bev_pool(feats (N, C), coords (N, 4) [x, y, z, b], B, D=nz, H=nx, W=ny) -> (B, C, nz, nx, ny)``, summing per cell."""
    c = feats.shape[1]
    out = feats.new_zeros(b, d, h, w, c)
    out.index_put_((coords[:, 3], coords[:, 2], coords[:, 0], coords[:, 1]), feats, accumulate=True)
    return out.permute(0, 4, 1, 2, 3).contiguous()


def six_cameras(h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``lidar2camera`` and 4x4 intrinsics ``(1, 6, 4, 4)`` of six cameras 60 degrees apart."""
    l2c, k = [], []
    for i in range(6):
        yaw = i * np.pi / 3 + 0.1
        m = np.eye(4)
        m[:3, :3] = [[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]]
        m[:3, 3] = [0.1 * i, -0.2, 0.3]
        l2c.append(m)
        km = np.eye(4)
        km[:3, :3] = [[0.55 * w, 0, w / 2 + 3], [0, 0.55 * w, h / 2 - 2], [0, 0, 1]]
        k.append(km)
    return torch.tensor(np.stack(l2c), dtype=torch.float32)[None], torch.tensor(np.stack(k), dtype=torch.float32)[None]


def augmentations() -> tuple[torch.Tensor, torch.Tensor]:
    """An image augmentation (scale 0.95, rotation 2 degrees, shift) per camera and a LiDAR one (rotation, scale, shift)."""
    a = np.deg2rad(2.0)
    img = np.eye(4)
    img[:2, :2] = 0.95 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    img[:2, 3] = [4.0, -3.0]
    b = np.deg2rad(10.0)
    lidar = np.eye(4)
    lidar[:3, :3] = 1.05 * np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    lidar[:3, 3] = [0.3, -0.2, 0.1]
    return torch.tensor(img, dtype=torch.float32).expand(1, 6, 4, 4).clone(), torch.tensor(lidar, dtype=torch.float32)[None]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-camera", action="store_true", help="only the LiDAR parts (the Swin forward is slow on CPU)")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--voxels", type=int, default=3000)
    args = parser.parse_args(argv)
    if not os.environ.get("OPCDET_ROOT") or not os.path.isdir(os.path.join(os.environ["OPCDET_ROOT"], "src", "pcdet")):
        print("skipped: set OPCDET_ROOT to a folder holding an OpenPCDet tree (src/) at commit 8cacccec and easydict (pydeps/)")
        return 0
    tool = load_tool(TOOL)
    # One thread: spconv 2.3.8's CPU SparseConv3d (stride 2) differs from run to run with more
    # (up to 1e-2 on these inputs), for OpenPCDet's model as for ours.
    torch.set_num_threads(1)
    from dgfusion.config import get_config
    from dgfusion.engine.convert import convert_state_dict
    from dgfusion.models import build_detector

    results: dict[str, dict] = {}

    def record(part: str, name: str, ours, theirs):
        results.setdefault(part, {})[name] = d = diff(ours, theirs)
        print(f"{part:10s} {name:28s} max abs {d['max_abs']:.3e}  max rel {d['max_rel']:.3e}", flush=True)

    t0 = time.time()
    names = ("transfusion_lidar",) if args.skip_camera else ("transfusion_lidar", "bevfusion")
    theirs_models = {}
    for name in names:
        _, ds, m = tool.build(name)
        m.dataset = ds
        randomise_norms(m, seed=1)
        theirs_models[name] = m
    torch.manual_seed(0)
    ours = build_detector(get_config("bevfusion_paper").model).eval()
    tf = theirs_models["transfusion_lidar"]
    conv = convert_state_dict(tf.state_dict(), ours, where="OpenPCDet TransFusion-L")
    assert not conv.unmapped, conv.unmapped
    ours.load_state_dict(conv.state_dict, strict=False)
    print(f"built and converted in {time.time() - t0:.1f} s", flush=True)

    with torch.no_grad():
        # 1. 3D backbone on given voxels
        bd = tool.lidar_3d_forward(tf, num_voxels=args.voxels)
        f_l = ours.lidar_encoder(bd["voxels"], bd["voxel_coords"], bd["voxel_num_points"], 1)
        record("3d", "spatial_features", f_l, bd["spatial_features"])

        # 2. BEV backbone + head on a given BEV map
        bev, bd2, res = tool.transfusion_bev_forward(tf)
        feats = ours.bev_backbone(bev)
        record("bev+head", "spatial_features_2d", feats, bd2["spatial_features_2d"])
        preds = ours.head(feats)
        compare_head("bev+head", preds, res, tf.dense_head, record, results)

        # 3. decoded boxes
        compare_decode(ours, tf, preds, res, results)

        if not args.skip_camera:
            compare_camera(ours, theirs_models["bevfusion"], record, results)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


def compare_head(part, preds, res, head, record, results):
    """Raw outputs per query. Queries are matched by (class, cell): OpenPCDet ranks the heatmap with
    ``argsort``, we with ``topk``, which order tied scores differently; the outputs of a query do not
    depend on the order (self-attention is permutation-equivariant)."""
    from dgfusion.models.heads.peaks import local_maxima

    hw = res["dense_heatmap"].shape[-2] * res["dense_heatmap"].shape[-1]
    heat = local_maxima(res["dense_heatmap"].sigmoid(), 3, (8, 9), suppress_border=True)
    theirs_key = heat.flatten(1).argsort(dim=-1, descending=True)[:, : preds["query_index"].shape[1]][0]
    assert bool(((theirs_key // hw) == head.query_labels[0]).all()), "the OpenPCDet query order was not reproduced"
    ours_key = (preds["query_labels"] * hw + preds["query_index"])[0]
    same_set = bool((ours_key.sort().values == theirs_key.sort().values).all())
    results.setdefault(part, {})["same_query_set"] = same_set
    print(f"{part:10s} same query set: {same_set}", flush=True)
    if not same_set:
        return
    pos = {int(k): i for i, k in enumerate(theirs_key)}
    perm = torch.tensor([pos[int(k)] for k in ours_key])
    record(part, "dense_heatmap", preds["dense_heatmap"], res["dense_heatmap"])
    code = preds["code"].transpose(1, 2)  # (B, 10, P)
    for name, (lo, hi) in {"center": (0, 2), "height": (2, 3), "dim": (3, 6), "rot": (6, 8), "vel": (8, 10)}.items():
        record(part, name, code[:, lo:hi], res[name][..., perm])
    record(part, "heatmap (class logits)", preds["cls_logits"].transpose(1, 2), res["heatmap"][..., perm])
    record(part, "query_heatmap_score", preds["query_heatmap_score"], res["query_heatmap_score"][..., perm])


def compare_decode(ours, tf, preds, res, results):
    orig = torch.Tensor.cuda
    torch.Tensor.cuda = lambda self, *a, **k: self  # OpenPCDet's decode moves a range to CUDA
    try:
        theirs = tf.dense_head.get_bboxes({k: v.clone() for k, v in res.items()})[0]
    finally:
        torch.Tensor.cuda = orig
    det = ours.head.decode(preds)[0]
    order = theirs["pred_scores"].argsort(descending=True)
    n_ours, n_theirs = len(det), len(order)
    out = {"boxes_ours": n_ours, "boxes_openpcdet": n_theirs}
    if n_ours == n_theirs:
        out.update(
            labels_equal=bool((det.labels + 1 == theirs["pred_labels"][order].long()).all()),
            scores=diff(det.scores, theirs["pred_scores"][order]),
            boxes=diff(det.boxes, theirs["pred_boxes"][order]),
        )
    results["decode"] = out
    print(f"decode     {out}", flush=True)


def compare_camera(ours, bf, record, results):
    from dgfusion.models.camera.lss import lidar_depth_maps
    from dgfusion.engine.convert import convert_state_dict

    conv = convert_state_dict(bf.state_dict(), ours, where="OpenPCDet BEVFusion")
    assert not conv.unmapped and not conv.not_loaded, (conv.unmapped, conv.not_loaded)
    ours.load_state_dict(conv.state_dict)
    g = torch.Generator().manual_seed(3)
    images = torch.randn(1, 6, 3, 256, 704, generator=g)
    t = time.time()
    bd = bf.image_backbone({"camera_imgs": images})
    bd = bf.neck(bd)
    t_theirs = time.time() - t
    cam = ours.camera_encoder
    t = time.time()
    levels = cam.backbone(images.flatten(0, 1))
    fpn = cam.neck(levels)
    print(f"camera     Swin + neck: OpenPCDet {t_theirs:.1f} s, ours {time.time() - t:.1f} s", flush=True)
    for i, (a, b) in enumerate(zip(levels, bd["image_features"])):
        record("camera", f"swin out {i + 1}", a, b)
    record("camera", "fpn level 0", fpn, bd["image_fpn"][0])

    l2c, k = six_cameras(256, 704)
    img_aug, lidar_aug = augmentations()
    lidar2image = k @ l2c
    camera2lidar = torch.linalg.inv(l2c)
    pts = torch.cat((torch.rand(20000, 3, generator=g) * torch.tensor([100.0, 100.0, 6.0]) - torch.tensor([50.0, 50.0, 3.0]),
                     torch.rand(20000, 2, generator=g)), 1)
    pts_aug = pts.clone()
    pts_aug[:, :3] = pts[:, :3] @ lidar_aug[0, :3, :3].T + lidar_aug[0, :3, 3]
    vt = bf.vtransform
    import pcdet.models.view_transforms.depth_lss as depth_lss

    depth_lss.bev_pool = torch_bev_pool
    batch = {"image_fpn": bd["image_fpn"], "camera_intrinsics": k, "camera2lidar": camera2lidar, "img_aug_matrix": img_aug,
             "lidar_aug_matrix": lidar_aug, "lidar2image": lidar2image,
             "points": torch.cat((torch.zeros(len(pts), 1), pts_aug), 1)}
    theirs_bev = vt(dict(batch))["spatial_features_img"]
    depth = lidar_depth_maps([pts_aug], lidar2image, img_aug, lidar_aug, (256, 704))
    from dgfusion.models.camera.lss import frustum_to_lidar

    geom = frustum_to_lidar(cam.vtransform.frustum, camera2lidar, k, img_aug, lidar_aug)
    theirs_geom = vt.get_geometry(camera2lidar[..., :3, :3], camera2lidar[..., :3, 3], k[..., :3, :3], img_aug[..., :3, :3],
                                  img_aug[..., :3, 3], extra_rots=lidar_aug[..., :3, :3], extra_trans=lidar_aug[..., :3, 3])
    record("camera", "frustum geometry (m)", geom, theirs_geom)
    feats = fpn.view(1, 6, *fpn.shape[1:])
    record("camera", "frustum features", cam.vtransform.lift(feats, depth), vt.get_cam_feats(bd["image_fpn"][0].view(1, 6, -1, 32, 88), depth))
    ours_bev = cam.vtransform(feats, camera2lidar, k, img_aug, lidar_aug, depth)
    record("camera", "camera BEV (pooled+down)", ours_bev, theirs_bev)
    lidar_bev = torch.randn(1, 256, 180, 180, generator=g)
    fused_theirs = bf.fuser({"spatial_features_img": theirs_bev, "spatial_features": lidar_bev})["spatial_features"]
    fused = ours.fuse(lidar_bev, ours_bev)
    record("fusion", "ConvFuser", fused, fused_theirs)
    # The head on the same fused map: a 1e-5 difference can swap near-tied heatmap cells at the
    # proposal cut-off, and self-attention mixes all queries.
    res = bf.dense_head.predict(bf.backbone_2d({"spatial_features": fused_theirs})["spatial_features_2d"])
    preds = ours.head(ours.bev_backbone(fused_theirs))
    compare_head("fusion", preds, res, bf.dense_head, record, results)


if __name__ == "__main__":
    sys.exit(main())
