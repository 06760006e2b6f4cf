"""Evaluation shared by ``evaluate_depth.py`` and ``evaluate_pose.py`` (paper §IV-A; docs/evaluation.md).

- ``depth``: the per-image depth protocol, named metrics, per-dataset ranges, alignments, a whole evaluation.
- ``pose``: 5-frame-snippet ATE / RE, Sim(3)-aligned trajectory error, translation-direction cosine.
- ``run_depth`` / ``run_pose``: what the two commands run (predictions, GT, outputs; their options are in
  ``endoufm.options.commands``).
- ``stored_options``: a checkpoint's options overlaid with the command line's, the default predictions file.
- ``figures``: figures with colour bars, montages, trajectory plots, the pictures of ``--visualize_dir``.

The zero-shot baseline's plain Depth Anything model is ``networks.depth_anything``.
"""

from .depth import (
    ALIGNMENTS,
    DATASET_PROTOCOLS,
    METRIC_NAMES,
    SUMMARY_KEYS,
    DepthEvalError,
    DepthEvaluation,
    DepthEvaluator,
    DepthMetrics,
    EvalProtocol,
    compute_depth_metrics,
    eval_protocol,
    evaluate_frame,
)
from .pose import (
    POSE_SUMMARY_KEYS,
    PoseEvalError,
    PoseEvaluation,
    PoseMetrics,
    evaluate_relative_poses,
    load_relative_poses,
    save_relative_poses,
)

__all__ = [
    "ALIGNMENTS", "DATASET_PROTOCOLS", "METRIC_NAMES", "SUMMARY_KEYS", "DepthEvalError", "DepthEvaluation",
    "DepthEvaluator", "DepthMetrics", "EvalProtocol", "compute_depth_metrics", "eval_protocol", "evaluate_frame",
    "POSE_SUMMARY_KEYS", "PoseEvalError", "PoseEvaluation", "PoseMetrics", "evaluate_relative_poses",
    "load_relative_poses", "save_relative_poses",
]
