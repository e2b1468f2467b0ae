"""Old path of :mod:`dgfusion.models.dgfusion.ifg`."""

from dgfusion.models.dgfusion.ifg import (
    NUM_KEY_SAMPLES,
    IFGOutput,
    InstanceFeatureGenerator,
    Instances,
    instance_features,
    key_sample_points,
    sample_bev,
)

__all__ = [
    "IFGOutput",
    "InstanceFeatureGenerator",
    "Instances",
    "NUM_KEY_SAMPLES",
    "instance_features",
    "key_sample_points",
    "sample_bev",
]
