"""DGFusion instance modules: IFG, DIPM, PGIE, IGPE and their losses."""
