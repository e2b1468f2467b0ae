"""Old path of :mod:`dgfusion.models.dgfusion.activity`."""

from dgfusion.models.dgfusion.activity import PAIR_KINDS, InstanceActivity, has_instance_modules

__all__ = ["InstanceActivity", "PAIR_KINDS", "has_instance_modules"]
