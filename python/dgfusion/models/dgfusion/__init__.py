"""DGFusion: its instance modules (IFG, DIPM, PGIE, IGPE), their config and losses, and the detector
(:mod:`.detector`, BEVFusion with those modules in its ``enhance`` stage).

Kept free of imports: :mod:`dgfusion.config` reads :mod:`.config` while the detector
module reads :mod:`dgfusion.config`.
"""
