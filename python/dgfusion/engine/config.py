"""Config of the training engine."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dgfusion.checks import at_least, fields_at_least


@dataclass
class TrainConfig:
    """Optimiser and schedule: AdamW (lr 1e-4, weight decay 0.01), cosine with warm-up."""

    epochs: int = 20
    batch_size: int = 2  # per process; the paper: 16 in total on 8 GPUs
    lr: float = 1.0e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500
    warmup_ratio: float = 0.33  # lr factor at step 0 of the warm-up
    min_lr_ratio: float = 1.0e-3
    grad_clip: float = 35.0
    amp: bool = True  # CUDA only
    amp_dtype: Literal["float16", "bfloat16"] = "float16"  # float16 uses a GradScaler
    seed: int = 0
    log_interval: int = 10
    max_steps: int | None = None  # caps the run (and the schedule) at this many optimiser steps
    # DDP: None = True for DGFusion (its modules see no input when a batch has no EIP).
    find_unused_parameters: bool | None = None

    def __post_init__(self) -> None:
        fields_at_least(self, "train", ("epochs", "batch_size"))
        fields_at_least(self, "train", ("warmup_steps",), low=0)
        at_least("config: train.max_steps", self.max_steps, 1)
