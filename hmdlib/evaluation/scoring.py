"""Score a method (a trained model or a fitted baseline) on one or more evaluation sets, one result per set.

    results = evaluate_method(method, [import_test_windows("cmu"), import_test_windows("amass")])
    print(format_results_table(results))

A method is an :class:`~hmdlib.models.HmdVAE` (predicted by :func:`hmdlib.models.predict`: the posterior
mean, or ``num_samples`` draws of ``z ~ q``) or a fitted :class:`~hmdlib.evaluation.baselines.Baseline`.
Each set is scored alone (a row per source), on all its windows or on a subset (``windows=``,
``max_windows=``; :func:`~hmdlib.evaluation.evaluation_sets.select_windows`), which the result states.

With ``S = num_samples > 1`` the metrics are those of a single sample, averaged over the S samples (the
mean over samples, windows, frames and joints), and two more describe their spread around the sample mean
``pbar = 1/S sum_s p_s``: ``sample_spread_cm`` = mean over windows, frames, joints of ``1/S sum_s |p_s - pbar|``,
``legs_sample_spread_cm`` the same over the legs. S samples of N windows hold ``S N 64 22 16`` numbers
(20 samples of 1,600 windows: 2.9 GB in float32, more while scored in float64): take a subset of the windows.

Beside the accuracy, every result has the smoothness of the prediction and of the truth per body part
(:func:`hmdlib.evaluation.smoothness.smoothness`: ``{part_}acceleration_cm_s2``, ``{part_}gt_...``,
``{part_}acceleration_ratio``, the same for ``jitter_km_s3``), and with ``S >= 2`` samples the interval
coverage of the samples (:func:`hmdlib.evaluation.interval_coverage.interval_coverage`, level
``interval_level``): ``{part_}interval_coverage_pct``, ``{part_}interval_width_cm`` (mean width of the
per-coordinate intervals), ``interval_level_pct`` and ``interval_expected_coverage_pct`` (what a calibrated
sampler with these S samples scores). ``part_`` is ``""`` for all joints, ``legs_``, ``upper_body_``,
``head_and_hands_``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.evaluation.baselines import Baseline
from hmdlib.evaluation.evaluation_sets import EvaluationSet, select_windows
from hmdlib.evaluation.interval_coverage import interval_coverage
from hmdlib.evaluation.metrics import evaluate_poses, per_joint_errors
from hmdlib.evaluation.smoothness import smoothness
from hmdlib.geometry import se3
from hmdlib.skeleton import LEGS

Tensor = torch.Tensor

__all__ = [
    "EvaluationResult",
    "predict_windows",
    "evaluate_method",
    "interval_metrics",
    "format_results_table",
    "RESULT_COLUMNS",
]


@dataclass
class EvaluationResult:
    """The metrics of one method on one set: ``metrics`` (:func:`evaluate_poses`, plus ``num_samples`` and,
    for ``S > 1``, the spread), ``per_joint`` (:func:`per_joint_errors`, arrays of shape (22,)), and the set
    (``evaluation_set``, the subset actually scored)."""

    evaluation_set: EvaluationSet
    metrics: dict[str, float]
    per_joint: dict[str, np.ndarray]

    @property
    def name(self) -> str:
        return self.evaluation_set.name

    def to_dict(self) -> dict:
        return {
            "set": self.evaluation_set.to_dict(),
            "description": self.evaluation_set.describe(),
            "metrics": dict(self.metrics),
            "per_joint": {k: np.asarray(v).tolist() for k, v in self.per_joint.items()},
        }


def _is_baseline(method) -> bool:
    return isinstance(method, Baseline)


def predict_windows(
    method,
    windows,
    *,
    mode: str = "mean",
    num_samples: int = 1,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Predicted poses of every frame of every window, in each window's frame.

    method: an ``HmdVAE`` or a fitted ``Baseline``; windows: a ``MotionWindows`` (N windows of L frames).
    mode: ``"mean"`` or ``"sample"`` (models only; baselines are deterministic).
    -> shape=[N, L, 22, 4, 4], or [S, N, L, 22, 4, 4] for ``mode="sample"`` with ``num_samples = S > 1``.
    """
    if not (isinstance(num_samples, int) and num_samples >= 1):
        raise ConfigError(f"num_samples: must be a positive integer, got {num_samples!r}")
    if _is_baseline(method):
        if mode != "mean" or num_samples != 1:
            raise ConfigError(
                f"{type(method).__name__} is deterministic: mode='mean', one prediction per frame"
            )
        return method.predict(windows)
    from hmdlib.models import HmdVAE, predict

    if not isinstance(method, HmdVAE):
        raise ConfigError(f"method: expected an HmdVAE or a fitted Baseline, got {type(method).__name__}")
    if mode == "mean" and num_samples != 1:
        raise ConfigError("num_samples > 1 needs mode='sample'")
    with torch.no_grad():
        return predict(method, windows, mode=mode, num_samples=num_samples, generator=generator)


def _truth(windows) -> Tensor:
    return torch.cat([b.global_poses for b in windows.iterate(64, shuffle=False)])


def _spread_cm(samples: Tensor, joints=None) -> float:
    p = se3.translation(samples.double())  # [S, N, L, 22, 3]
    if joints is not None:
        p = p[..., list(joints), :]
    return 100.0 * float(torch.linalg.vector_norm(p - p.mean(0), dim=-1).mean())


def _part_prefix(part: str) -> str:
    return "" if part == "all" else f"{part}_"


def interval_metrics(samples: Tensor, target: Tensor, level: float = 0.9) -> dict[str, float]:
    """The interval-coverage keys of a result. samples: shape=[S, N, L, 22, 4, 4], S >= 2; target: [N, L, 22, 4, 4].

    Every frame of every window is one example: its S sampled positions against its true positions.
    """
    cover = interval_coverage(se3.translation(samples).movedim(0, -3), se3.translation(target), level)
    out = {
        "interval_level_pct": 100.0 * cover.level,
        "interval_expected_coverage_pct": 100.0 * cover.expected,
    }
    widths = cover.width_by_body_part()
    for part, fraction in cover.by_body_part().items():
        out[f"{_part_prefix(part)}interval_coverage_pct"] = 100.0 * fraction
        out[f"{_part_prefix(part)}interval_width_cm"] = 100.0 * widths[part]
    return out


def evaluate_method(
    method,
    sets: EvaluationSet | Sequence[EvaluationSet],
    *,
    mode: str = "mean",
    num_samples: int = 1,
    generator: torch.Generator | None = None,
    windows: int | Sequence[int] | Tensor | None = None,
    max_windows: int | None = None,
    start_frame: int = 0,
    interval_level: float = 0.9,
) -> list[EvaluationResult]:
    """Score ``method`` on each set (one :class:`EvaluationResult` per set, in order).

    windows / max_windows: score a subset of each set's windows (:func:`select_windows`: an int ``k`` for
        every ``k``-th window, or an index; at most ``max_windows`` evenly spaced); the result's set records it.
    mode, num_samples, generator: as in :func:`predict_windows` (samples drawn from ``generator`` in order,
        set after set).
    start_frame: frames of each window left out of the metrics (:func:`evaluate_poses`).
    interval_level: the level of the samples' central intervals (``num_samples >= 2``; default 0.9).
    Raises MotionDataError for an empty set, ConfigError for an interval_level outside (0, 1).
    """
    if isinstance(sets, EvaluationSet):
        sets = [sets]
    if isinstance(interval_level, bool) or not (
        isinstance(interval_level, (int, float)) and 0.0 < interval_level < 1.0
    ):
        raise ConfigError(
            f"interval_level: must be strictly between 0 and 1 (e.g. 0.9), got {interval_level!r}"
        )
    results = []
    for s in sets:
        if len(s) == 0:
            raise MotionDataError(f"{s.name}: no test windows to score")
        index, selection = select_windows(len(s), windows, max_windows)
        if selection is not None:
            s = s.subset(index, selection)
        predicted = predict_windows(
            method, s.windows, mode=mode, num_samples=num_samples, generator=generator
        )
        target = _truth(s.windows)
        fps = float(s.windows.fps)
        expanded = target.expand_as(predicted) if predicted.dim() == target.dim() + 1 else target
        metrics = evaluate_poses(predicted, expanded, fps=fps, start_frame=start_frame)
        metrics["num_windows"] = float(len(s))
        metrics["num_samples"] = float(num_samples if mode == "sample" else 1)
        if predicted.dim() == target.dim() + 1:
            frames = predicted[:, :, start_frame:]
            metrics["sample_spread_cm"] = _spread_cm(frames)
            metrics["legs_sample_spread_cm"] = _spread_cm(frames, LEGS)
            metrics.update(interval_metrics(frames, target[:, start_frame:], interval_level))
        metrics.update(smoothness(predicted, target, fps, start_frame))
        per_joint = per_joint_errors(predicted, expanded, fps, start_frame)
        results.append(EvaluationResult(s, metrics, per_joint))
    return results


RESULT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mpjpe_cm", "MPJPE cm"),
    ("legs_position_error_cm", "legs cm"),
    ("velocity_error_cm_s", "vel err cm/s"),
    ("acceleration_cm_s2", "acc cm/s2"),
    ("gt_acceleration_cm_s2", "true acc cm/s2"),
    ("legs_acceleration_ratio", "legs acc/true"),
    ("mpjre_deg", "MPJRE deg"),
    ("jitter_km_s3", "jitter km/s3"),
)


def format_results_table(results: Sequence[EvaluationResult], title: str | None = None) -> str:
    """One row per set: its name, the windows scored, and the main metrics (:data:`RESULT_COLUMNS`)."""
    columns = list(RESULT_COLUMNS)
    if any("legs_sample_spread_cm" in r.metrics for r in results):
        columns.append(("legs_sample_spread_cm", "legs spread cm"))
    if any("interval_coverage_pct" in r.metrics for r in results):
        columns += [
            ("legs_interval_coverage_pct", "legs cover %"),
            ("interval_coverage_pct", "cover %"),
            ("interval_expected_coverage_pct", "calibrated %"),
        ]
    width = max([len("set")] + [len(r.name) for r in results]) + 2
    lines = [title] if title else []
    header = f"{'set':<{width}}{'windows':>12}" + "".join(f"{label:>16}" for _, label in columns)
    lines.append(header)
    for r in results:
        s = r.evaluation_set
        scored = f"{len(s)}/{s.total_windows}" if len(s) != s.total_windows else f"{len(s)}"
        row = f"{r.name:<{width}}{scored:>12}"
        row += "".join(f"{r.metrics.get(key, float('nan')):>16.3f}" for key, _ in columns)
        lines.append(row)
    return "\n".join(lines)
