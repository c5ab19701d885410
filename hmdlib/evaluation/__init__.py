"""Evaluation: the paper's metrics (Eqs. 8-12), the field's metrics, baselines, realism of motion."""

from hmdlib.evaluation.baselines import (
    BASELINE_FORMAT,
    BASELINES,
    Baseline,
    MeanPoseBaseline,
    MLPRegressorBaseline,
    NearestNeighbourBaseline,
    baseline_from_state,
    build_baseline,
    chordal_mean,
    load_baseline,
    save_baseline,
)
from hmdlib.evaluation.metrics import (
    METRIC_DESCRIPTIONS,
    evaluate_poses,
    finite_difference,
    format_metrics_table,
    per_joint_errors,
)

__all__ = [
    "BASELINE_FORMAT",
    "BASELINES",
    "Baseline",
    "MeanPoseBaseline",
    "MLPRegressorBaseline",
    "NearestNeighbourBaseline",
    "baseline_from_state",
    "build_baseline",
    "chordal_mean",
    "load_baseline",
    "save_baseline",
    "METRIC_DESCRIPTIONS",
    "evaluate_poses",
    "finite_difference",
    "format_metrics_table",
    "per_joint_errors",
]
