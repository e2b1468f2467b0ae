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
        # The 1x1 key conv as a contraction: ~10x faster than a 1-channel conv on the CPU, any layout.
        key = torch.einsum("bchw,c->bhw", camera_bev, self.key.weight.view(c).to(camera_bev.dtype)) + self.key.bias
        attention = key.reshape(b, h * w).softmax(dim=-1).view(b, h, w)  # (B, H, W)
        pooled = torch.einsum("bchw,bhw->bc", camera_bev, attention.to(camera_bev.dtype))  # (B, C)
        context = self.value(pooled.view(b, c, 1, 1))  # (B, C, 1, 1)
        return camera_bev + context
