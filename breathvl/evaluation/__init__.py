"""Evaluation: the metrics of SPEC.md ("Metrics"), per-case evaluation, HTML reports.

Library functions here take in-memory values (numpy arrays, :class:`~breathvl.geometry.Pose`,
:class:`~breathvl.io.case.Case` / :class:`~breathvl.io.case.Result`); only
:func:`evaluate_folders` and the report writers touch the file system.
"""

from breathvl.evaluation.branch_metrics import BranchMetrics, branch_metrics, depth_errors
from breathvl.evaluation.evaluate import (
    aggregate_metrics,
    evaluate,
    evaluate_folders,
    format_metrics_table,
)
from breathvl.evaluation.landmark_metrics import (
    LandmarkCounts,
    landmark_f1,
    landmark_threshold_px,
    match_landmarks,
)
from breathvl.evaluation.report import write_case_report, write_report
from breathvl.evaluation.trajectory_metrics import (
    TrajectoryMetrics,
    rotation_errors_deg,
    success_rate,
    trajectory_metrics,
    translation_errors_mm,
)

__all__ = [
    "BranchMetrics",
    "LandmarkCounts",
    "TrajectoryMetrics",
    "aggregate_metrics",
    "branch_metrics",
    "depth_errors",
    "evaluate",
    "evaluate_folders",
    "format_metrics_table",
    "landmark_f1",
    "landmark_threshold_px",
    "match_landmarks",
    "rotation_errors_deg",
    "success_rate",
    "trajectory_metrics",
    "translation_errors_mm",
    "write_case_report",
    "write_report",
]
