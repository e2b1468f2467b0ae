"""Old path of :mod:`dgfusion.models.dgfusion.dipm`."""

from dgfusion.models.dgfusion.dipm import DifficultyAwarePairMatcher, SampleMatches

__all__ = ["DifficultyAwarePairMatcher", "SampleMatches"]
