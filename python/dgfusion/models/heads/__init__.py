"""Detection heads on a BEV map: TransFusion (the detectors' head) and CenterPoint (DGFusion's proposal heads).

Their shared parts: heatmap targets (:mod:`.targets`), focal losses (:mod:`.losses`)
and heatmap peaks (:mod:`.peaks`).
"""

from dgfusion.models.heads.centerpoint import CenterPointHead
from dgfusion.models.heads.transfusion import TransFusionHead

__all__ = ["CenterPointHead", "TransFusionHead"]
