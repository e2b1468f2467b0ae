"""DGFusion: its instance modules (IFG, DIPM, PGIE, IGPE), their config and losses, and the detector
(:mod:`.detector`, BEVFusion with those modules in its ``enhance`` stage).

Kept free of imports: :mod:`dgfusion.models.config` reads :mod:`.config`, and the
detector reads :mod:`dgfusion.models.config`; importing the detector here would make a circle.
"""
