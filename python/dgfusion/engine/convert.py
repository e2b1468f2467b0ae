"""``dgfusion convert-checkpoint --from openpcdet``: OpenPCDet TransFusion-L / BEVFusion weights as our checkpoint.

OpenPCDet (commit 8cacccec) names its modules ``backbone_3d``, ``image_backbone``,
``neck``, ``vtransform``, ``fuser``, ``backbone_2d`` and ``dense_head``; :data:`RULES`
maps every one of its state_dict keys to a parameter or buffer of our
``bevfusion_paper`` layout (the LiDAR parts have the same keys in
``transfusion_l_paper``). Rearranged on the way:

- sparse-conv weights: OpenPCDet's released files come from spconv 1.x
  (``[k, k, k, in, out]``); ours are spconv 2.x (``[out, k, k, k, in]``). A weight in
  the 1.x layout (told apart by its shape) is permuted; a 2.x one is copied.
- the camera BEV ``downsample`` convs: OpenPCDet runs them on ``(x, y)`` maps, we on
  ``(y, x)`` maps, so their kernels are transposed (the same function).

Dropped, and listed in the output: ``global_step`` and the derived buffers
(``vtransform.frustum/dx/bx/nx``, Swin's ``relative_position_index``), which our
modules compute from the config.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from dgfusion.checks import require_file

#: Keys with no weights in them: our modules derive them from the config.
DERIVED = re.compile(r"^(global_step|vtransform\.(frustum|dx|bx|nx)|image_backbone\..*\.relative_position_index)$")

_BN = r"(weight|bias|running_mean|running_var|num_batches_tracked)"
_P = r"(weight|bias)"

#: ``(OpenPCDet pattern, our replacement)``, first match wins; ``<n>`` and ``[n]`` in a
#: replacement become ``n - 1`` (:func:`_renumber`).
RULES: tuple[tuple[str, str], ...] = (
    # VoxelResBackBone8x
    (rf"backbone_3d\.conv_input\.0\.weight", r"lidar_encoder.conv_input.conv.weight"),
    (rf"backbone_3d\.conv_input\.1\.{_BN}", r"lidar_encoder.conv_input.bn.\1"),
    (rf"backbone_3d\.conv([1-4])\.0\.0\.weight", r"lidar_encoder.stages.<\1>.0.conv.weight"),
    (rf"backbone_3d\.conv([1-4])\.0\.1\.{_BN}", r"lidar_encoder.stages.<\1>.0.bn.\2"),
    (rf"backbone_3d\.conv([1-4])\.(\d+)\.(conv[12]\.weight|bn[12]\.{_BN})", r"lidar_encoder.stages.<\1>.\2.\3"),
    (rf"backbone_3d\.conv_out\.0\.weight", r"lidar_encoder.conv_out.conv.weight"),
    (rf"backbone_3d\.conv_out\.1\.{_BN}", r"lidar_encoder.conv_out.bn.\1"),
    # SwinTransformer (our Swin keeps mmdetection's names)
    (r"image_backbone\.(.+)", r"camera_encoder.backbone.\1"),
    # GeneralizedLSSFPN (BasicBlock2D conv/bn -> Sequential 0/1)
    (rf"neck\.(lateral_convs|fpn_convs)\.(\d+)\.conv\.weight", r"camera_encoder.neck.\1.\2.0.weight"),
    (rf"neck\.(lateral_convs|fpn_convs)\.(\d+)\.bn\.{_BN}", r"camera_encoder.neck.\1.\2.1.\3"),
    # DepthLSSTransform
    (r"vtransform\.(dtransform|depthnet|downsample)\.(\d+)\.(.+)", r"camera_encoder.vtransform.\1.\2.\3"),
    # ConvFuser
    (r"fuser\.conv\.0\.weight", r"fuser.conv.weight"),
    (rf"fuser\.conv\.1\.{_BN}", r"fuser.norm.\1"),
    # BaseBEVBackbone: OpenPCDet's blocks open with a ZeroPad2d (index 0); ours pad in the conv
    (r"backbone_2d\.blocks\.(\d+)\.(\d+)\.(.+)", r"bev_backbone.backbone.stages.\1.[\2].\3"),
    (r"backbone_2d\.deblocks\.(\d+)\.(\d+)\.(.+)", r"bev_backbone.neck.deblocks.\1.\2.\3"),
    # TransFusionHead
    (rf"dense_head\.shared_conv\.{_P}", r"head.shared_conv.\1"),
    (r"dense_head\.heatmap_head\.0\.conv\.weight", r"head.heatmap_head.0.weight"),
    (rf"dense_head\.heatmap_head\.0\.bn\.{_BN}", r"head.heatmap_head.1.\1"),
    (rf"dense_head\.heatmap_head\.1\.{_P}", r"head.heatmap_head.3.\1"),
    (rf"dense_head\.class_encoding\.{_P}", r"head.class_encoding.\1"),
    (r"dense_head\.decoder\.self_attn\.(.+)", r"head.decoder.self_attn.\1"),
    (r"dense_head\.decoder\.multihead_attn\.(.+)", r"head.decoder.cross_attn.\1"),
    (rf"dense_head\.decoder\.linear1\.{_P}", r"head.decoder.ffn.0.\1"),
    (rf"dense_head\.decoder\.linear2\.{_P}", r"head.decoder.ffn.3.\1"),
    (rf"dense_head\.decoder\.norm([1-3])\.{_P}", r"head.decoder.norms.<\1>.\2"),
    (r"dense_head\.decoder\.self_posembed\.position_embedding_head\.(.+)", r"head.decoder.query_pos.net.\1"),
    (r"dense_head\.decoder\.cross_posembed\.position_embedding_head\.(.+)", r"head.decoder.key_pos.net.\1"),
    (r"dense_head\.prediction_head\.(\w+)\.0\.0\.weight", r"head.branches.\1.0.weight"),
    (rf"dense_head\.prediction_head\.(\w+)\.0\.1\.{_BN}", r"head.branches.\1.1.\2"),
    (rf"dense_head\.prediction_head\.(\w+)\.1\.{_P}", r"head.branches.\1.3.\2"),
)
_COMPILED = tuple((re.compile(p + "$"), r) for p, r in RULES)


def _renumber(name: str) -> str:
    """``<n>`` -> ``n - 1`` (OpenPCDet counts stages and norms from 1); ``[n]`` -> ``n - 1`` (the ZeroPad2d shift)."""
    return re.sub(r"[<\[](\d+)[>\]]", lambda m: str(int(m.group(1)) - 1), name)


def our_key(key: str) -> str | None:
    """Our name for an OpenPCDet key, ``None`` when no rule matches."""
    for pattern, repl in _COMPILED:
        if pattern.match(key):
            return _renumber(pattern.sub(repl, key))
    return None


def _rearrange(key: str, value: torch.Tensor, target: torch.Size) -> torch.Tensor | None:
    """``value`` in our layout for ``target``'s shape, or ``None`` when it does not fit."""
    if key.startswith("camera_encoder.vtransform.downsample.") and value.dim() == 4:
        value = value.transpose(-1, -2)  # (x, y) kernels -> (y, x)
    if value.shape == target:
        return value
    if value.dim() == 5 and value.permute(4, 0, 1, 2, 3).shape == target:  # spconv 1.x [k, k, k, in, out]
        return value.permute(4, 0, 1, 2, 3).contiguous()
    return None


@dataclass
class Conversion:
    """The result of :func:`convert_state_dict`: our state dict and what happened to each source key."""

    state_dict: dict[str, torch.Tensor]
    mapped: dict[str, str] = field(default_factory=dict)  # OpenPCDet key -> ours
    dropped: list[str] = field(default_factory=list)  # derived buffers and global_step
    unmapped: list[str] = field(default_factory=list)  # source keys with no place in our model
    not_loaded: list[str] = field(default_factory=list)  # our keys no source key filled (left at init)
    rearranged: list[str] = field(default_factory=list)  # spconv 1.x weights permuted, kernels transposed


def convert_state_dict(source: dict[str, torch.Tensor], model: torch.nn.Module, where: str = "checkpoint") -> Conversion:
    """Maps an OpenPCDet state dict onto ``model``'s; ``ValueError`` naming ``where`` and the key for a shape that does not fit."""
    ours = model.state_dict()
    out = Conversion(state_dict={})
    for key, value in source.items():
        if DERIVED.match(key):
            out.dropped.append(key)
            continue
        name = our_key(key)
        if name is None or name not in ours:
            out.unmapped.append(key)
            continue
        fitted = _rearrange(name, value, ours[name].shape)
        if fitted is None:
            raise ValueError(
                f"{where}: key {key!r} has shape {tuple(value.shape)}, our {name!r} needs {tuple(ours[name].shape)}"
            )
        if fitted is not value:
            out.rearranged.append(key)
        out.state_dict[name] = fitted.to(ours[name].dtype)
        out.mapped[key] = name
    out.not_loaded = [k for k in ours if k not in out.state_dict]
    return out


def read_openpcdet(path: str | Path) -> dict[str, torch.Tensor]:
    """The model state of an OpenPCDet ``.pth`` (``model_state``, ``state_dict`` or a bare state dict)."""
    file = require_file(path, "checkpoint")
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a truncated or foreign file
        raise ValueError(f"checkpoint {file}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from exc
    if isinstance(obj, dict):
        for wrapper in ("model_state", "state_dict", "model"):
            if isinstance(obj.get(wrapper), dict):
                obj = obj[wrapper]
                break
    if not isinstance(obj, dict) or not obj or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()):
        raise ValueError(f"checkpoint {file}: holds no state dict of tensors (an OpenPCDet file has one under 'model_state')")
    state = {k.removeprefix("module."): v for k, v in obj.items()}
    if not any(k.startswith(("backbone_3d.", "dense_head.")) for k in state):
        raise ValueError(
            f"checkpoint {file}: not an OpenPCDet TransFusion-L / BEVFusion model (no backbone_3d. or dense_head. keys; "
            f"first keys: {', '.join(list(state)[:3])})"
        )
    return state


def convert_checkpoint(
    src: str | Path, dst: str | Path, config: str, *, allow_partial: bool = False, log: Callable[[str], None] = print
) -> Conversion:
    """Converts OpenPCDet file ``src`` into our checkpoint ``dst`` for the named config.

    Every source key must map (else ``ValueError`` naming them) and every key of our
    model must be filled, unless ``allow_partial``: then the unmapped source keys and
    our keys left at their initial values are listed.
    """
    from dgfusion.config.presets import load_config
    from dgfusion.config.schema import to_dict
    from dgfusion.engine.checkpoint import FORMAT, save_checkpoint
    from dgfusion.models import build_detector

    cfg = load_config(config)
    state = read_openpcdet(src)  # before building the model: a bad file fails fast
    torch.manual_seed(0)
    model = build_detector(cfg.model)
    conv = convert_state_dict(state, model, where=f"checkpoint {src}")
    if not allow_partial:
        check_complete(conv, src, cfg.name)
    full = model.state_dict()
    full.update(conv.state_dict)
    save_checkpoint(
        {"format": FORMAT, "config_name": cfg.name, "config": to_dict(cfg), "model": full, "epoch": 0, "epoch_step": 0,
         "step": 0, "source": {"format": "openpcdet", "file": str(src), "keys": len(state)}},
        dst,
    )  # fmt: skip
    log(f"converted {len(conv.mapped)} of {len(state)} keys of {src} into {dst} (config {cfg.name})")
    log(f"dropped {len(conv.dropped)} keys our modules derive from the config: {_few(conv.dropped)}")
    if conv.rearranged:
        log(f"rearranged {len(conv.rearranged)} weights (spconv 1.x layout, (x, y) kernels)")
    if conv.unmapped:
        log(f"not converted ({len(conv.unmapped)}): {', '.join(conv.unmapped)}")
    if conv.not_loaded:
        log(f"left at initial values ({len(conv.not_loaded)}): {', '.join(conv.not_loaded)}")
    return conv


def check_complete(conv: Conversion, src: str | Path, config_name: str) -> None:
    """``ValueError`` naming the source keys with no place in our model and our keys the file does not fill."""
    parts = []
    if conv.unmapped:
        parts.append(f"{len(conv.unmapped)} keys of {src} have no place in config {config_name!r}: {_few(conv.unmapped)}")
    if conv.not_loaded:
        parts.append(f"{len(conv.not_loaded)} keys of our model are not in the file: {_few(conv.not_loaded)}")
    if parts:
        raise ValueError("; ".join(parts) + " (--allow-partial converts the rest)")


def _few(keys: list[str], n: int = 5) -> str:
    return ", ".join(keys[:n]) + (f" (+{len(keys) - n} more)" if len(keys) > n else "")
