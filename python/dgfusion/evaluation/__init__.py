"""Evaluation on the nuScenes devkit (never a re-implementation of mAP/NDS).

:mod:`dgfusion.evaluation.nuscenes` is the edge between our boxes and the devkit:

``export_results(detections, metas, class_names=CLASS_NAMES) -> dict``
    Per-sample :class:`~dgfusion.structures.Detections` (LiDAR frame) and their metas
    (``token``, ``lidar2ego``, ``ego2global``; what ``NuScenesDataset`` puts in
    ``Sample.meta``, and what info records hold) -> the results dict (global frame, wlh
    sizes, quaternions, velocities, default attributes). ``write_results(results, path)``
    saves it. ``lidar_boxes_to_global`` and ``default_attribute`` are the pieces.
``run_detection_eval(nusc_or_data_root, results_path, eval_set, output_dir, *, config=None,
sample_tokens=None) -> dict``
    The devkit's ``DetectionEval(...).evaluate()``; returns its summary (``mean_ap``,
    ``nd_score``, ``tp_errors``, ``mean_dist_aps``, ``label_tp_errors``, ...) and writes
    ``metrics_summary.json`` / ``metrics_details.json``. ``format_metrics(summary)``
    prints it as the devkit does.
``make_detection_eval(nusc, results_path, eval_set, output_dir, *, config=None,
sample_tokens=None) -> DetectionEval``
    The constructed evaluator (GT and predictions loaded and filtered by the devkit) for
    callers that need the boxes or per-class metric data; ``sample_tokens`` pads the
    results to the split and restricts the evaluation with
    ``restrict_to_samples(evaluator, tokens)``.
``detection_config(name_or_json)``
    The devkit's metric settings. ``eval_set`` is always a devkit split name (``mini_val``,
    ``val``, or a custom split of ``<version>/splits.json``): the data stage names
    versions and splits (:mod:`dgfusion.data.nuscenes_splits`: ``find_version``,
    ``split_sample_tokens``, ...) and opens the devkit
    (:func:`dgfusion.data.readers.nuscenes.open_nuscenes`, also here as ``load_nusc``).

Breakdowns by hardness/distance, recall and run comparison live in ``breakdown``,
``recall`` and ``compare``.
"""
