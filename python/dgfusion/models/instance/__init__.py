"""Old path of :mod:`dgfusion.models.dgfusion` (and of :mod:`dgfusion.models.heads.centerpoint`,
:mod:`dgfusion.models.heads.layout`): one re-export module per old submodule."""
