"""Training, evaluation and prediction for any dgfusion detector.

Python API (each also a ``dgfusion`` sub-command):

- ``dgfusion.engine.train.train(cfg, data_root, work_dir, ...)`` and ``fit(model, dataset,
  cfg, work_dir, ...)``: the training loop (one process or ``torchrun`` DDP, exact resume).
- ``dgfusion.engine.evaluate.evaluate(cfg, checkpoint, data_root, ...)``: a checkpoint over an
  eval split -> nuScenes results JSON -> the devkit's metrics.
- ``dgfusion.engine.predict.predict(cfg, checkpoint, data_root, ...)``: boxes in the LiDAR
  frame for chosen samples.

Nothing is imported here: ``dgfusion.config.detector`` imports ``dgfusion.engine.config`` while
it is itself being imported.
"""
