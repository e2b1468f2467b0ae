"""Convolutions that follow the memory layout of their input (the camera BEV map is channels-last)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def memory_format_of(x: torch.Tensor) -> torch.memory_format:
    """``torch.channels_last`` when ``x (B, C, H, W)`` is stored channels-last (and not plain contiguous)."""
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, padding: int = 0) -> torch.Tensor:
    """``F.conv2d`` with ``weight`` in the memory format of ``x``.

    The CPU (oneDNN) convolution runs a channels-last input natively only with a
    channels-last weight; with a contiguous weight it reorders the input first, which
    doubles the time of the proposal heads' 3x3 convs on the camera map and makes a
    1x1 conv ~15x slower. A 1x1 conv is a matmul over the channels (~5x faster than
    oneDNN's for the proposal heads' few output channels), returned in the input's layout.
    """
    if weight.shape[-2:] == (1, 1) and padding == 0:
        if memory_format_of(x) == torch.channels_last:
            return F.linear(x.permute(0, 2, 3, 1), weight.flatten(1), bias).permute(0, 3, 1, 2)
        b, _, h, w = x.shape
        y = torch.matmul(weight.flatten(1), x.flatten(2))  # (B, O, H * W)
        return (y if bias is None else y + bias.view(1, -1, 1)).view(b, -1, h, w)
    return F.conv2d(x, weight.contiguous(memory_format=memory_format_of(x)), bias, padding=padding)
