"""Swin Transformer (Liu et al. 2021) in the module layout of mmdetection / OpenPCDet.

The state_dict keys are mmdetection's (``patch_embed.projection``, ``stages.i.blocks.j.
attn.w_msa.qkv``, ``ffn.layers.0.0``, ``stages.i.downsample.reduction``, ``norm{i}``),
so the nuImages-pretrained Swin-T of the BEVFusion recipe loads as it is;
:func:`timm_to_ours` maps timm / original-Swin files. Behaviour as mmdetection:
feature maps are padded on the right and bottom to whole windows (zeros) before
the cyclic shift, the shifted-window mask is built on the padded map (-100 between
regions), patch merging concatenates each 2 x 2 neighbourhood in ``nn.Unfold`` order
(channel ``c * 4 + 2 * dy + dx``), and the stages in ``out_indices`` are returned
(NCHW) after their own LayerNorm ``norm{i}``, before the stage's patch merging.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

# With the camera config, whose backbone-name check needs them; OWN_BACKBONES is re-exported (its old home).
from dgfusion.models.config import OWN_BACKBONES, SwinSpec


def relative_position_index(window: int) -> torch.Tensor:
    """``(w*w, w*w)`` index into the ``(2w - 1)^2`` bias table: row-major
    ``(dy + w - 1) * (2w - 1) + (dx + w - 1)`` for the offset of query from key."""
    ys, xs = torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
    y, x = ys.flatten(), xs.flatten()
    dy = y[:, None] - y[None, :] + window - 1
    dx = x[:, None] - x[None, :] + window - 1
    return dy * (2 * window - 1) + dx


class WindowMSA(nn.Module):
    """Multi-head self-attention inside windows with a learned relative position bias.

    ``forward(x (B', w*w, C), mask (nW, w*w, w*w) | None) -> (B', w*w, C)``.
    """

    def __init__(self, dims: int, heads: int, window: int):
        super().__init__()
        self.heads = heads
        self.scale = (dims // heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)
        # Derived from the window size: not part of the weights.
        self.register_buffer("relative_position_index", relative_position_index(window), persistent=False)
        self.qkv = nn.Linear(dims, 3 * dims)
        self.proj = nn.Linear(dims, dims)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        attn = (q * self.scale) @ k.transpose(-2, -1)
        bias = self.relative_position_bias_table[self.relative_position_index.reshape(-1)].reshape(n, n, -1)
        attn = attn + bias.permute(2, 0, 1).unsqueeze(0)
        if mask is not None:
            nw = mask.shape[0]
            attn = (attn.view(b // nw, nw, self.heads, n, n) + mask[None, :, None]).view(b, self.heads, n, n)
        x = (attn.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, n, c)
        return self.proj(x)


def window_partition(x: torch.Tensor, window: int) -> torch.Tensor:
    """``(B, H, W, C)`` -> ``(B * nW, window * window, C)``, windows row-major."""
    b, h, w, c = x.shape
    x = x.view(b, h // window, window, w // window, window, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, window * window, c)


def window_reverse(windows: torch.Tensor, window: int, h: int, w: int) -> torch.Tensor:
    """Inverse of :func:`window_partition` -> ``(B, H, W, C)``."""
    c = windows.shape[-1]
    x = windows.view(-1, h // window, w // window, window, window, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, h, w, c)


def shift_mask(h: int, w: int, window: int, shift: int, device) -> torch.Tensor:
    """``(nW, w*w, w*w)`` additive mask (0 or -100) keeping attention within the regions a cyclic shift joined."""
    regions = torch.zeros(1, h, w, 1, device=device)
    bounds = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    label = 0
    for rows in bounds:
        for cols in bounds:
            regions[:, rows, cols, :] = label
            label += 1
    win = window_partition(regions, window).squeeze(-1)  # (nW, w*w)
    diff = win.unsqueeze(1) - win.unsqueeze(2)
    return torch.zeros_like(diff).masked_fill(diff != 0, -100.0)


class ShiftWindowMSA(nn.Module):
    """Pads to whole windows, cyclically shifts by ``shift``, attends within windows, undoes both."""

    def __init__(self, dims: int, heads: int, window: int, shift: int, drop_path: float):
        super().__init__()
        self.window, self.shift = window, shift
        self.w_msa = WindowMSA(dims, heads, window)
        self.drop = _drop_path(drop_path)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        b, _, c = x.shape
        h, w = hw
        ws = self.window
        x = x.view(b, h, w, c)
        x = F.pad(x, (0, 0, 0, (ws - w % ws) % ws, 0, (ws - h % ws) % ws))
        hp, wp = x.shape[1:3]
        mask = None
        if self.shift:
            x = torch.roll(x, shifts=(-self.shift, -self.shift), dims=(1, 2))
            mask = shift_mask(hp, wp, ws, self.shift, x.device)
        x = window_reverse(self.w_msa(window_partition(x, ws), mask), ws, hp, wp)
        if self.shift:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        return self.drop(x[:, :h, :w].reshape(b, h * w, c))


def _drop_path(p: float) -> nn.Module:
    from timm.layers import DropPath

    return DropPath(p) if p > 0 else nn.Identity()


class FFN(nn.Module):
    """``Linear, GELU, Linear`` with drop path and the residual added (mmcv's ``FFN`` keys)."""

    def __init__(self, dims: int, hidden: int, drop_path: float):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(dims, hidden), nn.GELU()), nn.Linear(hidden, dims))
        self.drop = _drop_path(drop_path)

    def forward(self, x: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
        return identity + self.drop(self.layers(x))


class SwinBlock(nn.Module):
    """Pre-norm block: ``x + attn(norm1(x))``, then ``x + ffn(norm2(x))``."""

    def __init__(self, dims: int, heads: int, hidden: int, window: int, shift: int, drop_path: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dims)
        self.attn = ShiftWindowMSA(dims, heads, window, shift, drop_path)
        self.norm2 = nn.LayerNorm(dims)
        self.ffn = FFN(dims, hidden, drop_path)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), hw)
        return self.ffn(self.norm2(x), x)


class PatchMerging(nn.Module):
    """2 x 2 neighbourhoods (``nn.Unfold`` order) -> LayerNorm(4C) -> Linear(4C, 2C); odd sizes are zero-padded."""

    def __init__(self, dims: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * dims)
        self.reduction = nn.Linear(4 * dims, 2 * dims, bias=False)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> tuple[torch.Tensor, tuple[int, int]]:
        b, _, c = x.shape
        h, w = hw
        x = x.view(b, h, w, c).permute(0, 3, 1, 2)
        x = F.pad(x, (0, w % 2, 0, h % 2))
        x = F.unfold(x, 2, stride=2).transpose(1, 2)  # (B, L', 4C)
        return self.reduction(self.norm(x)), ((h + 1) // 2, (w + 1) // 2)


class SwinStage(nn.Module):
    """``depth`` blocks (every second one shifted by half a window), then optional patch merging."""

    def __init__(self, dims: int, depth: int, heads: int, spec: SwinSpec, drop_paths: list[float], downsample: bool):
        super().__init__()
        ws = spec.window_size
        self.blocks = nn.ModuleList(
            SwinBlock(dims, heads, spec.mlp_ratio * dims, ws, ws // 2 if i % 2 else 0, drop_paths[i]) for i in range(depth)
        )
        self.downsample = PatchMerging(dims) if downsample else None

    def forward(self, x: torch.Tensor, hw: tuple[int, int]):
        """Returns ``(next stage input, its hw, this stage's output, its hw)``."""
        for block in self.blocks:
            x = block(x, hw)
        if self.downsample is None:
            return x, hw, x, hw
        merged, merged_hw = self.downsample(x, hw)
        return merged, merged_hw, x, hw


class PatchEmbed(nn.Module):
    """``patch x patch`` stride-``patch`` conv + LayerNorm; sizes padded right/bottom to whole patches."""

    def __init__(self, dims: int, patch: int):
        super().__init__()
        self.patch = patch
        self.projection = nn.Conv2d(3, dims, patch, stride=patch)
        self.norm = nn.LayerNorm(dims)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        p = self.patch
        x = F.pad(x, (0, (p - x.shape[-1] % p) % p, 0, (p - x.shape[-2] % p) % p))
        x = self.projection(x)
        hw = (x.shape[2], x.shape[3])
        return self.norm(x.flatten(2).transpose(1, 2)), hw


class SwinTransformer(nn.Module):
    """``images (B', 3, H, W)`` -> ``[(B', C_i, H / 2^(i+2), W / 2^(i+2)) for i in out_indices]``.

    ``channels`` / ``reductions`` describe the returned levels (as timm's ``feature_info``).
    """

    def __init__(self, spec: SwinSpec, out_indices: tuple[int, ...], drop_path_rate: float = 0.0):
        super().__init__()
        n = len(spec.depths)
        if not out_indices or any(i < 0 or i >= n for i in out_indices):
            raise ValueError(f"camera.out_indices {tuple(out_indices)}: Swin has stages 0..{n - 1}")
        self.out_indices = tuple(out_indices)
        self.patch_embed = PatchEmbed(spec.embed_dims, spec.patch_size)
        rates = torch.linspace(0, drop_path_rate, sum(spec.depths)).tolist()
        dims = [spec.embed_dims * 2**i for i in range(n)]
        self.stages = nn.ModuleList(
            SwinStage(dims[i], spec.depths[i], spec.num_heads[i], spec, rates[sum(spec.depths[:i]) : sum(spec.depths[: i + 1])], i < n - 1)
            for i in range(n)
        )
        for i in self.out_indices:
            self.add_module(f"norm{i}", nn.LayerNorm(dims[i]))
        self.channels = [dims[i] for i in self.out_indices]
        self.reductions = [spec.patch_size * 2**i for i in self.out_indices]
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x, hw = self.patch_embed(images)
        outs = []
        for i, stage in enumerate(self.stages):
            x, next_hw, out, out_hw = stage(x, hw)
            if i in self.out_indices:
                out = getattr(self, f"norm{i}")(out)
                outs.append(out.view(-1, *out_hw, out.shape[-1]).permute(0, 3, 1, 2).contiguous())
            hw = next_hw
        return outs


def unfold_order(weight: torch.Tensor, dim: int) -> torch.Tensor:
    """Reorders a patch-merging axis of ``4C`` from the original Swin / timm concatenation
    ``[(0,0), (1,0), (0,1), (1,1)]`` blocks of ``C`` (``(dy, dx)``) to ``nn.Unfold``'s ``c * 4 + 2 dy + dx``."""
    w = weight.movedim(dim, 0)
    c = w.shape[0] // 4
    w = w.reshape(4, c, *w.shape[1:])[[0, 2, 1, 3]].transpose(0, 1).reshape(4 * c, *w.shape[1:])
    return w.movedim(0, dim)


_TIMM_BLOCK = (
    (r"attn\.(qkv|proj|relative_position_bias_table)", r"attn.w_msa.\1"),
    (r"mlp\.fc1", "ffn.layers.0.0"),
    (r"mlp\.fc2", "ffn.layers.1"),
)


def timm_to_ours(state: dict[str, torch.Tensor], model: SwinTransformer) -> tuple[dict[str, torch.Tensor], list[str]]:
    """A timm or original-Swin state dict in our keys; returns ``(mapped, skipped keys)``.

    timm >= 0.9 keeps stage ``i``'s patch merging at the start of ``layers.{i+1}``, the
    original Swin at the end of ``layers.{i}``: the reduction's input width tells them
    apart. The final ``norm`` is our last stage's ``norm{i}``. Derived buffers
    (``relative_position_index``, ``attn_mask``) and the classifier are skipped.
    """
    dims = [s.blocks[0].norm1.normalized_shape[0] for s in model.stages]
    last = len(dims) - 1
    out: dict[str, torch.Tensor] = {}
    skipped: list[str] = []
    for key, value in state.items():
        new = None
        if key.startswith("patch_embed."):
            new = key.replace("patch_embed.proj.", "patch_embed.projection.")
        elif m := re.match(r"layers\.(\d+)\.blocks\.(\d+)\.(.*)", key):
            rest = m.group(3)
            for pattern, repl in _TIMM_BLOCK:
                rest = re.sub(pattern, repl, rest)
            new = f"stages.{m.group(1)}.blocks.{m.group(2)}.{rest}"
        elif m := re.match(r"layers\.(\d+)\.downsample\.(norm|reduction)\.(weight|bias)", key):
            width = value.shape[-1] if m.group(2) == "reduction" else value.shape[0]
            stage = next((i for i, d in enumerate(dims) if 4 * d == width), None)
            if stage is not None:
                value = unfold_order(value, value.dim() - 1 if m.group(2) == "reduction" else 0)
                new = f"stages.{stage}.downsample.{m.group(2)}.{m.group(3)}"
        elif key in ("norm.weight", "norm.bias") and last in model.out_indices:
            new = f"norm{last}.{key.split('.')[1]}"
        if new is None or new.endswith(("relative_position_index", "attn_mask")):
            skipped.append(key)
        else:
            out[new] = value
    return out, skipped


@dataclass
class WeightsReport:
    """What :func:`load_swin_weights` did: the file's layout, our keys it filled,
    our keys it left at their initial values, and the file's keys it did not use."""

    path: str
    layout: str
    loaded: list[str]
    missing: list[str]
    skipped: list[str]

    def summary(self) -> str:
        more = f"; not loaded: {', '.join(self.missing[:4])}{' ...' if len(self.missing) > 4 else ''}" if self.missing else ""
        return (
            f"camera.pretrained_path {self.path}: {self.layout} layout, {len(self.loaded)} tensors loaded, "
            f"{len(self.missing)} left at init, {len(self.skipped)} of the file's keys unused{more}"
        )


def load_swin_weights(model: SwinTransformer, path: str) -> WeightsReport:
    """Loads an mmdetection (keys under ``backbone.``), timm / original-Swin, or our own
    Swin state dict from ``path`` into ``model``; ``ValueError`` naming the file (and key)
    for an unreadable file, a file of another model or a mis-shaped tensor."""
    from dgfusion.checks import require_file

    file = require_file(path, "camera.pretrained_path")
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a truncated or foreign file
        raise ValueError(f"camera.pretrained_path {file}: not a readable weights file ({type(exc).__name__}: {exc})") from exc
    for wrapper in ("state_dict", "model", "module"):
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"camera.pretrained_path {file}: not a state dict of tensors")
    state = {k.removeprefix("module."): v for k, v in obj.items()}
    if any(k.startswith("backbone.") for k in state):
        layout = "mmdetection"
        skipped = [k for k in state if not k.startswith("backbone.")]
        mapped = {k.removeprefix("backbone."): v for k, v in state.items() if k.startswith("backbone.")}
    elif any(k.startswith("layers.") for k in state):
        layout = "timm"
        mapped, skipped = timm_to_ours(state, model)
    else:
        layout, mapped, skipped = "dgfusion", dict(state), []
    ours = model.state_dict()
    usable = {}
    for key, value in mapped.items():
        if key not in ours:
            skipped.append(key)
        elif tuple(value.shape) != tuple(ours[key].shape):
            raise ValueError(
                f"camera.pretrained_path {file}: key {key!r} has shape {tuple(value.shape)}, the backbone expects {tuple(ours[key].shape)}"
            )
        else:
            usable[key] = value
    if not usable:
        raise ValueError(f"camera.pretrained_path {file}: no key fits the Swin backbone (first keys: {', '.join(list(state)[:3])})")
    model.load_state_dict(usable, strict=False)
    missing = [k for k in ours if k not in usable]
    return WeightsReport(str(file), layout, sorted(usable), missing, sorted(skipped))
