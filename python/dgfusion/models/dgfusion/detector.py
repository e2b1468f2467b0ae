"""DGFusion: BEVFusion with the Instance Match Modules and the Dual-guided Modules."""

from __future__ import annotations

import torch

from dgfusion.models.bevfusion import BEVFusion
from dgfusion.models.config import ModelConfig, as_model_config
from dgfusion.models.dgfusion.activity import SampleEnhancement, measure_enhancement
from dgfusion.models.dgfusion.dipm import DifficultyAwarePairMatcher, SampleMatches
from dgfusion.models.dgfusion.igpe import IGPE
from dgfusion.models.dgfusion.ifg import NUM_KEY_SAMPLES, InstanceFeatureGenerator
from dgfusion.models.dgfusion.losses import CosineLoss
from dgfusion.models.dgfusion.pgie import PGIE

# Loss terms DGFusion adds (already weighted by lambda_2..lambda_4); every other term
# of the loss dict is the final head's L_H and gets lambda_1.
INSTANCE_LOSS_KEYS = ("loss_lidar_proposals", "loss_camera_proposals", "loss_cos")


class DGFusion(BEVFusion):
    """BEVFusion whose ``enhance`` stage runs IFG -> DIPM -> PGIE / IGPE (Fig. 2 of the paper).

    Switches (``cfg.dgfusion``): ``use_instance_match=False`` is the plain BEVFusion
    path (no proposal heads, no extra losses, head losses unweighted);
    ``use_pgie`` / ``use_igpe`` leave ``F_C`` / ``F_L`` untouched when off (with PGIE
    off there is no ``L_Cos`` either, as the paper computes it "during the PGIE").

    Loss in training mode: ``lambda_1 * L_H`` (each head term scaled) plus
    ``loss_lidar_proposals = lambda_2 L_L``, ``loss_camera_proposals = lambda_3 L_C``,
    ``loss_cos = lambda_4 L_Cos``; the engine just sums the dict.

    ``last_matches``: the :class:`SampleMatches` of each sample of the last forward
    (EIP / C-HIP / L-HIP indices with the instances' centres, labels and scores).
    ``last_enhancement``: with ``measure_enhancement`` on, in eval mode, the
    :class:`SampleEnhancement` of each sample of the last forward (how much PGIE changed the
    camera map it received and IGPE changed ``F_L``, overall and near the GT centres); else
    empty. ``measure_enhancement`` is off by default (the measurement costs about 5% of a
    ``dgfusion_small`` eval forward on a CPU: not for predict or profile); ``run_inference``
    turns it on while it collects an ``InstanceActivity``.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        cfg = as_model_config(cfg)
        if cfg.dgfusion is None:
            raise ValueError("DGFusion: cfg.dgfusion is None (that config describes a BEVFusion detector)")
        super().__init__(cfg)
        self.dg = self.cfg.dgfusion  # the model's own copy
        self.last_matches: list[SampleMatches] = []
        self.last_enhancement: list[SampleEnhancement] = []
        self.measure_enhancement = False
        if not self.dg.use_instance_match:
            return
        lidar_channels, camera_channels = cfg.lidar.out_channels, cfg.camera.out_channels
        samples = NUM_KEY_SAMPLES[self.dg.key_samples]
        self.ifg = InstanceFeatureGenerator(lidar_channels, camera_channels, self.dg, self.bev_grid)
        self.dipm = DifficultyAwarePairMatcher(self.dg.eta, self.dg.grouping)
        if self.dg.use_pgie:
            self.pgie = PGIE(samples * lidar_channels, camera_channels, self.bev_grid)
            self.cos_loss = CosineLoss()
        if self.dg.use_igpe:
            self.igpe = IGPE(samples * camera_channels, lidar_channels, self.bev_grid)

    def enhance(self, lidar_bev: torch.Tensor, camera_bev: torch.Tensor, batch) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``F_L (B, C_L, H, W)``, ``F_C (B, C_C, H, W)`` -> ``(F_L^Enh, F_C^Enh, weighted losses)``."""
        if not self.dg.use_instance_match:
            return lidar_bev, camera_bev, {}
        _, l2, l3, l4 = self.dg.loss_weights
        ifg = self.ifg(lidar_bev, camera_bev)
        matches = [self.dipm(li, ci) for li, ci in zip(ifg.lidar, ifg.camera)]
        self.last_matches = matches
        self.last_enhancement = []
        losses: dict[str, torch.Tensor] = {}
        if self.training:
            losses["loss_lidar_proposals"] = l2 * self.ifg.lidar_head.loss(ifg.lidar_preds, batch.gt_boxes, batch.gt_labels)
            losses["loss_camera_proposals"] = l3 * self.ifg.camera_head.loss(ifg.camera_preds, batch.gt_boxes, batch.gt_labels)
        camera_out = ifg.camera_context if self.dg.fuse_context_map else camera_bev
        camera_in, lidar_out = camera_out, lidar_bev
        if self.dg.use_pgie:
            pgie = self.pgie(camera_out, ifg.lidar, ifg.camera, matches)
            camera_out = pgie.camera_bev
            if self.training:
                losses["loss_cos"] = l4 * self.cos_loss(pgie.eip_lidar, pgie.eip_camera)
        if self.dg.use_igpe:
            lidar_out = self.igpe(lidar_bev, ifg.lidar, ifg.camera, matches)
        if self.measure_enhancement and not self.training:
            # Pairs can form and still leave the maps almost as they were: evaluate reports how much.
            gt_boxes = getattr(batch, "gt_boxes", None)
            self.last_enhancement = measure_enhancement(
                lidar_bev.shape[0],
                self.bev_grid,
                pgie=(camera_in, camera_out) if self.dg.use_pgie else None,
                igpe=(lidar_bev, lidar_out) if self.dg.use_igpe else None,
                gt_centres=None if gt_boxes is None else [b[:, :2] for b in gt_boxes],
            )
        return lidar_out, camera_out, losses

    def forward(self, batch):
        """Training: the weighted loss dict; evaluation: ``list[Detections]`` (as BEVFusion)."""
        out = super().forward(batch)
        if not (self.training and self.dg.use_instance_match):
            return out
        l1 = self.dg.loss_weights[0]
        return {key: value if key in INSTANCE_LOSS_KEYS else l1 * value for key, value in out.items()}
