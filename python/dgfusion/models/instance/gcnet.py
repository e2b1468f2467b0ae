"""GCNet-style global context on the camera BEV map (``F_C -> F_C'``)."""

from __future__ import annotations

import torch
from torch import nn


class GlobalContext(nn.Module):
    """``F_C' = F_C + softmax(F_C^k) @ F_C^v`` (the paper's Sec. III-B1, after GCNet).

    A 1x1 conv gives the key map ``F_C^k (B, 1, H, W)``, softmax over all ``H*W``
    cells gives attention weights, a second 1x1 conv gives the value map
    ``F_C^v (B, C, H, W)``; their matrix product is one context vector per sample
    ``(B, C, 1, 1)``, added to every cell. The value conv starts at zero (as GCNet
    zero-initialises its last transform layer) so that ``F_C' == F_C`` at the start
    of training and the pretrained camera branch is not disturbed.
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
        attention = self.key(camera_bev).reshape(b, 1, h * w).softmax(dim=-1)  # (B, 1, HW)
        values = self.value(camera_bev).reshape(b, c, h * w)  # (B, C, HW)
        context = torch.bmm(values, attention.transpose(1, 2))  # (B, C, 1)
        return camera_bev + context.reshape(b, c, 1, 1)
