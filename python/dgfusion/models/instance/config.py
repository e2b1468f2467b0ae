"""Config of the DGFusion modules (IFG, DIPM, PGIE, IGPE) and their losses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class DGFusionConfig:
    """Every switch of the paper's ablations, with the paper's values as defaults."""

    use_instance_match: bool = True
    use_pgie: bool = True
    use_igpe: bool = True
    gamma: float = 0.7  # proposal score threshold
    eta: float = 0.7  # EIP IoU threshold
    grouping: Literal["collision", "cbgs", "none"] = "cbgs"  # strategies (a), (b), (c)
    key_samples: Literal["center", "center_midpoints", "center_vertices", "center_vertices_midpoints"] = "center_midpoints"
    loss_weights: tuple[float, float, float, float] = (0.99, 1.0e-4, 1.0e-4, 1.0e-2)
