"""Evaluation: the paper's metrics (Eqs. 8-12), the field's metrics, smoothness and the samples' interval
coverage per body part, baselines, realism of motion, and the test sets a method is scored on (whole datasets
or held-out splits, one result per set)."""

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
from hmdlib.evaluation.body_parts import BODY_PARTS, PARTS_AND_ALL, mean_by_body_part
from hmdlib.evaluation.evaluation_sets import (
    EvaluationSet,
    held_out_test_windows,
    import_test_windows,
    select_windows,
)
from hmdlib.evaluation.interval_coverage import (
    IntervalCoverage,
    expected_interval_coverage,
    interval_coverage,
    interval_rank,
    sample_interval,
)
from hmdlib.evaluation.metrics import (
    METRIC_DESCRIPTIONS,
    evaluate_poses,
    finite_difference,
    format_metrics_table,
    per_joint_errors,
)
from hmdlib.evaluation.scoring import (
    EvaluationResult,
    evaluate_method,
    format_results_table,
    interval_metrics,
    predict_windows,
)
from hmdlib.evaluation.smoothness import derivative_magnitudes, smoothness, smoothness_by_body_part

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
    "EvaluationSet",
    "import_test_windows",
    "held_out_test_windows",
    "select_windows",
    "EvaluationResult",
    "evaluate_method",
    "format_results_table",
    "predict_windows",
    "interval_metrics",
    "BODY_PARTS",
    "PARTS_AND_ALL",
    "mean_by_body_part",
    "IntervalCoverage",
    "expected_interval_coverage",
    "interval_coverage",
    "interval_rank",
    "sample_interval",
    "derivative_magnitudes",
    "smoothness",
    "smoothness_by_body_part",
]
