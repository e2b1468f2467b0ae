"""Config of the DGFusion modules (IFG, DIPM, PGIE, IGPE) and their losses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from dgfusion.conventions import CLASS_NAMES

# CenterPoint's six nuScenes task groups (class names as in ``conventions.CLASS_NAMES``).
CENTERPOINT_TASKS: tuple[tuple[str, ...], ...] = (
    ("car",),
    ("truck", "construction_vehicle"),
    ("bus", "trailer"),
    ("barrier",),
    ("motorcycle", "bicycle"),
    ("pedestrian", "traffic_cone"),
)


GroupingStrategy = Literal["collision", "cbgs", "none"]  # strategies (a), (b), (c)
KeySampleStrategy = Literal["center", "center_midpoints", "center_vertices", "center_vertices_midpoints"]
GROUPINGS, KEY_SAMPLES = get_args(GroupingStrategy), get_args(KeySampleStrategy)


@dataclass
class DGFusionConfig:
    """Every switch of the paper's ablations, with the paper's values as defaults.

    ``grouping`` is strategy (a) ``"collision"``, (b) ``"cbgs"``, (c) ``"none"``, or an
    explicit list of 10 group ids (one per class in ``CLASS_NAMES`` order).
    ``key_samples``: the IFG sampling strategies of Table "sampling strategy"
    (centre only; centre + 4 vertices; centre + 4 boundary mid-points (the paper's
    choice); centre + vertices + mid-points), concatenated in that order.
    ``loss_weights`` are ``(lambda_1 .. lambda_4)`` for head, LiDAR proposals,
    camera proposals, cosine loss.

    The ``proposal_*`` fields are the CenterPoint proposal heads (nuScenes
    settings: 64-channel 3x3 shared conv and heads, two convs per head, Gaussian
    overlap 0.1, min radius 2, code weights with 0.2 on velocity, regression
    weight 0.25, at most 83 boxes per task as CenterPoint's post-NMS cap);
    ``proposal_shared_kernel`` is the shared conv's size (CenterPoint: 3).
    ``fuse_context_map``: the camera map that goes on to PGIE and the fuser is ``F_C``
    (False: Algorithm 1 takes ``F_C``; ``F_C'`` serves the proposals) or ``F_C'`` (True).
    """

    use_instance_match: bool = True
    use_pgie: bool = True
    use_igpe: bool = True
    gamma: float = 0.7  # proposal score threshold
    eta: float = 0.7  # EIP IoU threshold
    grouping: GroupingStrategy | tuple[int, ...] = "cbgs"
    key_samples: KeySampleStrategy = "center_midpoints"
    loss_weights: tuple[float, float, float, float] = (0.99, 1.0e-4, 1.0e-4, 1.0e-2)
    fuse_context_map: bool = False
    proposal_tasks: tuple[tuple[str, ...], ...] = CENTERPOINT_TASKS
    proposal_channels: int = 64
    proposal_head_convs: int = 2
    proposal_shared_kernel: int = 3
    proposals_per_task: int = 83
    proposal_nms_kernel: int = 3
    gaussian_overlap: float = 0.1
    min_radius: int = 2
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
    regression_weight: float = 0.25

    def __post_init__(self) -> None:
        for name in ("gamma", "eta"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"dgfusion.{name}: expected a value in [0, 1], got {value}")
        self._check_choices()
        if len(self.loss_weights) != 4:
            raise ValueError(f"dgfusion.loss_weights: expected 4 values (lambda_1 .. lambda_4), got {self.loss_weights}")
        if len(self.code_weights) != 10:
            raise ValueError(f"dgfusion.code_weights: expected 10 values, got {len(self.code_weights)}")
        if any(w < 0 for w in self.loss_weights):
            raise ValueError(f"dgfusion.loss_weights: expected non-negative weights, got {self.loss_weights}")
        for name in ("proposal_channels", "proposal_head_convs", "proposals_per_task"):
            if getattr(self, name) < 1:
                raise ValueError(f"dgfusion.{name}: expected a positive integer, got {getattr(self, name)}")
        for name in ("proposal_nms_kernel", "proposal_shared_kernel"):
            if getattr(self, name) < 1 or getattr(self, name) % 2 == 0:
                raise ValueError(f"dgfusion.{name}: expected an odd positive size, got {getattr(self, name)}")
        unknown = [name for task in self.proposal_tasks for name in task if name not in CLASS_NAMES]
        if unknown or not self.proposal_tasks:
            raise ValueError(f"dgfusion.proposal_tasks: expected groups of {CLASS_NAMES}, got unknown {unknown}")

    def _check_choices(self) -> None:
        """The string choices and explicit group ids, checked here too for configs built in Python."""
        if self.key_samples not in KEY_SAMPLES:
            raise ValueError(f"dgfusion.key_samples: expected one of {list(KEY_SAMPLES)}, got {self.key_samples!r}")
        if isinstance(self.grouping, str):
            if self.grouping not in GROUPINGS:
                raise ValueError(f"dgfusion.grouping: expected one of {list(GROUPINGS)} or 10 group ids, got {self.grouping!r}")
            return
        ids = tuple(self.grouping)
        if len(ids) != 10 or not all(isinstance(g, int) and not isinstance(g, bool) and g >= 0 for g in ids):
            raise ValueError(f"dgfusion.grouping: an explicit list needs 10 group ids >= 0, got {ids}")
