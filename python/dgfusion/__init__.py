"""dgfusion: dual-guided LiDAR-camera fusion for robust 3D object detection.

The paper's modules (IFG, DIPM, PGIE, IGPE) on a BEVFusion baseline, for
nuScenes-format data. Geometry and matching kernels are Rust (``dgfusion._core``);
learned parts are torch.
"""

__version__ = "0.1.0"

from dgfusion.conventions import CLASS_NAMES, BevGrid  # noqa: E402

__all__ = ["CLASS_NAMES", "BevGrid", "__version__"]
