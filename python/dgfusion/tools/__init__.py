"""Command-line tools around the detectors.

- :mod:`dgfusion.tools.profile`: ``dgfusion profile`` — per-component latency of
  DGFusion and its baseline (``profile_pair``, ``profile_model``, ``StageTimer``);
- :mod:`dgfusion.tools.visualize`: ``dgfusion visualize`` — BEV, camera, instance-pair
  and training-curve PNGs (``draw_bev``, ``draw_cameras``, ``draw_pairs``, ``draw_curves``);
- :mod:`dgfusion.tools.demo`: ``dgfusion demo`` — the end-to-end demo (``run_demo``).
"""
