"""GCNet-style global context on the camera BEV map (``F_C -> F_C'``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GlobalContext(nn.Module):
    """``F_C' = F_C + softmax(F_C^k) @ F_C^v`` (the paper's Sec. III-B1, after GCNet).

    A 1x1 conv gives the key map ``F_C^k (B, 1, H, W)``, softmax over all ``H*W``
    cells gives attention weights, a second 1x1 conv gives the value map
    ``F_C^v (B, C, H, W)``; their matrix product is one context vector per sample
    ``(B, C, 1, 1)``, added to every cell. The value conv starts at zero (as GCNet
    zero-initialises its last transform layer) so that ``F_C' == F_C`` at the start
    of training and the pretrained camera branch is not disturbed.

    The value conv is linear and the attention weights sum to 1, so
    ``softmax(F_C^k) @ value(F_C) == value(softmax(F_C^k) @ F_C)``: we pool first and
    apply the value conv to the ``(B, C)`` pooled vector (as GCNet does), ``H*W``
    times less work than the value map.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.key = nn.Conv2d(channels, 1, kernel_size=1)
        self.value = nn.Conv2d(channels, channels, kernel_size=1)
        nn.init.zeros_(self.value.weight)
        nn.init.zeros_(self.value.bias)

    def forward(self, camera_bev: torch.Tensor) -> torch.Tensor:
        """``camera_bev (B, C, H, W)`` -> ``(B, C, H, W)``."""
        b, c, h, w = camera_bev.shape
        # Cells x channels as a view in either layout (channels-last: contiguous); the 1x1
        # convs as matrix-vector products, several times faster than convs on the CPU.
        cells = camera_bev.permute(0, 2, 3, 1).reshape(b, h * w, c)
        dtype = camera_bev.dtype
        key = torch.matmul(cells, self.key.weight.view(c).to(dtype)) + self.key.bias.to(dtype)  # (B, H * W)
        attention = key.softmax(dim=-1)
        pooled = torch.matmul(attention.unsqueeze(1), cells).squeeze(1)  # (B, C)
        context = F.linear(pooled, self.value.weight.view(c, c).to(dtype), self.value.bias.to(dtype))
        return camera_bev + context.view(b, c, 1, 1)
