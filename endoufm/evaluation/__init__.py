"""Evaluation shared by ``evaluate_depth.py`` and ``evaluate_pose.py`` (REFERENCE §8; docs/evaluation.md).

- ``depth``: the per-image depth protocol, named metrics, per-dataset ranges, alignments, the runner.
- ``pose``: 5-frame-snippet ATE / RE, Sim(3)-aligned trajectory error, translation-direction cosine, the runner.
- ``zero_shot``: a plain Depth Anything model (official head) for the zero-shot baseline.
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
