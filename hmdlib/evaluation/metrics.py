"""Pose-error metrics: the paper's (Dittadi et al. 2021, Sec. 5.3, Eqs. 8-12) and the field's (AvatarPoser, AGRoL).

All metrics take global SE(3) joint poses of shape ``(..., T, 22, 4, 4)`` (time on axis -4, the leading axes are
windows) in metres, the frame of the windows they come from (see :mod:`hmdlib.data.windows`). Every value in the
returned dictionaries carries its unit in its name (``_cm``, ``_cm_s``, ``_cm_s2``, ``_km_s3``, ``_deg``). Time
derivatives are backward finite differences *inside each window* (no derivative across window borders), with
``dt = 1 / fps``:

    v_t = (p_t - p_{t-1}) fps,   a_t = (p_t - 2 p_{t-1} + p_{t-2}) fps^2,
    j_t = (p_t - 3 p_{t-1} + 3 p_{t-2} - p_{t-3}) fps^3.

A mean "over windows, frames and joints" is the plain mean over all (window, frame, joint) entries; since every
window has the same length this is also the mean of the per-window means (Eq. 8). docs/evaluation.md lists every
formula.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
import torch

from hmdlib.evaluation.body_parts import PARTS_AND_ALL
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import (
    HANDS,
    HEAD,
    LEGS,
    LOWER_BODY,
    NUM_JOINTS,
    PELVIS,
    UPPER_BODY,
    global_to_local_rotations,
)

Tensor = torch.Tensor

__all__ = [
    "METRIC_DESCRIPTIONS",
    "finite_difference",
    "evaluate_poses",
    "per_joint_errors",
    "format_metrics_table",
]

M_TO_CM = 100.0
RAD_TO_DEG = 180.0 / np.pi

BODY_JOINTS_WITHOUT_ROOT = tuple(range(1, NUM_JOINTS))
"""The 21 joints of SMPL's ``pose_body`` (root excluded): AvatarPoser's and AGRoL's MPJRE joint set."""

METRIC_DESCRIPTIONS: dict[str, str] = {
    "position_error_cm": "Eq. 8: mean ||p_pred - p_true|| over windows, frames, joints",
    "velocity_error_cm_s": "Eqs. 9-10: mean ||v_pred - v_true||, v by backward difference * fps",
    "acceleration_cm_s2": "Eqs. 11-12: mean ||a_pred||, a by second difference * fps^2 (prediction)",
    "gt_acceleration_cm_s2": "Eqs. 11-12 on the ground truth, for reference",
    "legs_position_error_cm": "Eq. 8 over the legs (hips, knees, ankles, feet)",
    "legs_velocity_error_cm_s": "Eqs. 9-10 over the legs",
    "legs_acceleration_cm_s2": "Eqs. 11-12 over the legs (prediction)",
    "legs_gt_acceleration_cm_s2": "Eqs. 11-12 over the legs (ground truth)",
    "mpjpe_cm": "MPJPE: mean per-joint position error (= position_error_cm)",
    "mpjve_cm_s": "MPJVE: mean per-joint velocity error (= velocity_error_cm_s)",
    "mpjre_deg": "MPJRE: mean geodesic angle between local rotations, joints 1-21",
    "mpjre_aa_deg": "MPJRE as coded by AvatarPoser/AGRoL: mean |axis-angle difference| per component, joints 1-21",
    "mpjgre_deg": "mean geodesic angle between global rotations, all joints",
    "root_rotation_error_deg": "geodesic angle between pelvis rotations",
    "upper_pe_cm": "position error over the upper body (spine, neck, head, collars, arms)",
    "lower_pe_cm": "position error over the lower body (pelvis and legs)",
    "root_pe_cm": "position error of the pelvis",
    "head_pe_cm": "position error of the head",
    "hand_pe_cm": "position error of the wrists",
    "head_rotation_error_deg": "geodesic angle between head rotations (global)",
    "hand_rotation_error_deg": "geodesic angle between wrist rotations (global)",
    "jitter_km_s3": "mean ||j_pred||, j by third difference * fps^3 (AGRoL's jitter, in km/s^3)",
    "gt_jitter_km_s3": "jitter of the ground truth",
}


def _check_poses(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 4 or x.shape[-3:] != (NUM_JOINTS, 4, 4):
        raise ValueError(f"{name} must have shape (..., T, {NUM_JOINTS}, 4, 4), got {tuple(x.shape)}")


def _check_pair(predicted: Tensor, target: Tensor) -> None:
    _check_poses("predicted", predicted)
    _check_poses("target", target)
    if predicted.shape != target.shape:
        raise ValueError(
            f"predicted and target must have the same shape, got {tuple(predicted.shape)} and {tuple(target.shape)}"
        )
    for name, x in (("predicted", predicted), ("target", target)):
        if x.numel() == 0:
            raise ValueError(f"{name} is empty (shape {tuple(x.shape)}): nothing to score")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf")


def _check_fps(fps: float) -> float:
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps!r}")
    return float(fps)


def _check_start_frame(start_frame: int, T: int) -> None:
    if (
        isinstance(start_frame, bool)
        or not isinstance(start_frame, numbers.Integral)
        or not 0 <= start_frame < T
    ):
        raise ValueError(f"start_frame must be an integer in [0, {T}), got {start_frame!r}")


def _check_joints(name: str, joints: Sequence[int]) -> tuple[int, ...]:
    joints = tuple(joints)
    if not joints or not all(
        isinstance(j, numbers.Integral) and not isinstance(j, bool) and 0 <= j < NUM_JOINTS for j in joints
    ):
        raise ValueError(
            f"{name} must be a non-empty set of joint indices in [0, {NUM_JOINTS}), got {joints!r}"
        )
    return joints


def finite_difference(x: Tensor, order: int, fps: float, dim: int = -3) -> Tensor:
    """Backward finite difference of ``order`` (1: velocity, 2: acceleration, 3: jerk) along ``dim``, times fps^order.

    x: shape=[..., T, ...] -> shape=[..., T - order, ...]; entry t is the derivative at frame t + order.
    """
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    if x.shape[dim] <= order:
        raise ValueError(f"need more than {order} frames on axis {dim} for a difference of order {order}")
    return torch.diff(x, n=order, dim=dim) * fps**order if order else x


def _mean_norm(x: Tensor, joints: Sequence[int]) -> float:
    """Mean Euclidean norm over the last axis, over all leading entries, of joints ``joints`` (axis -2)."""
    return float(torch.linalg.vector_norm(x[..., list(joints), :], dim=-1).mean())


def _angles(A: Tensor, B: Tensor, joints: Sequence[int]) -> Tensor:
    return so3.geodesic_angle(A[..., list(joints), :, :], B[..., list(joints), :, :])


def _axis_angle_component_error(A: Tensor, B: Tensor, joints: Sequence[int]) -> float:
    """AvatarPoser/AGRoL's MPJRE: mean |aa_A - aa_B| over the 3 axis-angle components, wrapped into [-pi, pi]."""
    diff = so3.log(B[..., list(joints), :, :]) - so3.log(A[..., list(joints), :, :])
    diff = torch.remainder(diff + np.pi, 2 * np.pi) - np.pi
    return float(diff.abs().mean())


def evaluate_poses(
    predicted: Tensor,
    target: Tensor,
    fps: float = 30.0,
    joints: Sequence[int] | None = None,
    legs: Sequence[int] = LEGS,
    start_frame: int = 0,
) -> dict[str, float]:
    """All metrics of a prediction against the truth, as a dict of floats (units in the names).

    predicted, target: shape=[..., T, 22, 4, 4] global joint poses in metres (the window's frame).
    fps: frame rate of the windows (paper: 30 Hz, dt = 1/30 s).
    joints: the "full body" joint set of Eqs. 8-12, MPJPE, MPJVE and jitter (default: all 22 joints).
    legs: the legs joint set of Eqs. 8-12 (default :data:`hmdlib.skeleton.LEGS`).
    start_frame: frames before it are left out of every metric (e.g. the first 15 frames of a window, which
        sequence models see with a history padded by the first frame); derivatives still use the frames
        before ``start_frame`` as their backward neighbours.

    The keys and formulas are in :data:`METRIC_DESCRIPTIONS` and docs/evaluation.md. Needs ``T - start_frame >= 1``
    and ``T >= 4`` (for the jerk).
    """
    _check_pair(predicted, target)
    T = predicted.shape[-4]
    _check_start_frame(start_frame, T)
    if T < 4:
        raise ValueError(f"need at least 4 frames per window (for the jerk), got T = {T}")
    fps = _check_fps(fps)
    joints = tuple(range(NUM_JOINTS)) if joints is None else _check_joints("joints", joints)
    legs = _check_joints("legs", legs)
    start_frame = int(start_frame)

    pred = predicted.detach().to(torch.float64)
    true = target.detach().to(torch.float64)
    p_pred, p_true = se3.translation(pred), se3.translation(true)  # [..., T, J, 3]
    R_pred, R_true = se3.rotation(pred), se3.rotation(true)

    def from_frame(x: Tensor, order: int) -> Tensor:
        # x[..., k, :, :] is the derivative at frame k + order; keep frames >= max(start_frame, order)
        return x[..., max(start_frame - order, 0) :, :, :]

    pos_err = from_frame(p_pred - p_true, 0)
    vel_err = from_frame(finite_difference(p_pred - p_true, 1, fps), 1)
    acc_pred = from_frame(finite_difference(p_pred, 2, fps), 2)
    acc_true = from_frame(finite_difference(p_true, 2, fps), 2)
    jerk_pred = from_frame(finite_difference(p_pred, 3, fps), 3)
    jerk_true = from_frame(finite_difference(p_true, 3, fps), 3)

    R_pred_s, R_true_s = R_pred[..., start_frame:, :, :, :], R_true[..., start_frame:, :, :, :]
    local_pred = global_to_local_rotations(R_pred_s)
    local_true = global_to_local_rotations(R_true_s)

    out: dict[str, float] = {}
    for prefix, js in (("", joints), ("legs_", legs)):
        out[f"{prefix}position_error_cm"] = M_TO_CM * _mean_norm(pos_err, js)
        out[f"{prefix}velocity_error_cm_s"] = M_TO_CM * _mean_norm(vel_err, js)
        out[f"{prefix}acceleration_cm_s2"] = M_TO_CM * _mean_norm(acc_pred, js)
        out[f"{prefix}gt_acceleration_cm_s2"] = M_TO_CM * _mean_norm(acc_true, js)
    out["mpjpe_cm"] = out["position_error_cm"]
    out["mpjve_cm_s"] = out["velocity_error_cm_s"]
    out["mpjre_deg"] = RAD_TO_DEG * float(_angles(local_pred, local_true, BODY_JOINTS_WITHOUT_ROOT).mean())
    out["mpjre_aa_deg"] = RAD_TO_DEG * _axis_angle_component_error(
        local_pred, local_true, BODY_JOINTS_WITHOUT_ROOT
    )
    out["mpjgre_deg"] = RAD_TO_DEG * float(_angles(R_pred_s, R_true_s, joints).mean())
    out["root_rotation_error_deg"] = RAD_TO_DEG * float(_angles(R_pred_s, R_true_s, (PELVIS,)).mean())
    out["upper_pe_cm"] = M_TO_CM * _mean_norm(pos_err, UPPER_BODY)
    out["lower_pe_cm"] = M_TO_CM * _mean_norm(pos_err, LOWER_BODY)
    out["root_pe_cm"] = M_TO_CM * _mean_norm(pos_err, (PELVIS,))
    out["head_pe_cm"] = M_TO_CM * _mean_norm(pos_err, (HEAD,))
    out["hand_pe_cm"] = M_TO_CM * _mean_norm(pos_err, HANDS)
    out["head_rotation_error_deg"] = RAD_TO_DEG * float(_angles(R_pred_s, R_true_s, (HEAD,)).mean())
    out["hand_rotation_error_deg"] = RAD_TO_DEG * float(_angles(R_pred_s, R_true_s, HANDS).mean())
    out["jitter_km_s3"] = _mean_norm(jerk_pred, joints) / 1000.0
    out["gt_jitter_km_s3"] = _mean_norm(jerk_true, joints) / 1000.0
    out["num_windows"] = float(int(np.prod(predicted.shape[:-4], dtype=np.int64)))
    out["num_frames"] = float(T - start_frame)
    return out


def per_joint_errors(
    predicted: Tensor, target: Tensor, fps: float = 30.0, start_frame: int = 0
) -> dict[str, np.ndarray]:
    """Per-joint errors for figures (joints coloured by error): arrays of shape (22,), float64.

    Keys: ``position_cm`` (Eq. 8 per joint), ``velocity_cm_s`` (Eq. 10 per joint), ``rotation_deg`` (geodesic
    angle of the local rotations), ``global_rotation_deg``, ``acceleration_cm_s2`` and ``gt_acceleration_cm_s2``.
    predicted, target: shape=[..., T, 22, 4, 4]; the mean is over all leading axes and frames >= start_frame.
    """
    _check_pair(predicted, target)
    T = predicted.shape[-4]
    if T < 3:
        raise ValueError(f"need at least 3 frames per window (for the acceleration), got T = {T}")
    _check_start_frame(start_frame, T)
    start_frame, fps = int(start_frame), _check_fps(fps)
    pred = predicted.detach().to(torch.float64)
    true = target.detach().to(torch.float64)
    p_pred, p_true = se3.translation(pred), se3.translation(true)
    R_pred = se3.rotation(pred)[..., start_frame:, :, :, :]
    R_true = se3.rotation(true)[..., start_frame:, :, :, :]
    J = NUM_JOINTS

    def per_joint(x: Tensor, order: int) -> np.ndarray:
        x = x[..., max(start_frame - order, 0) :, :, :]
        return torch.linalg.vector_norm(x, dim=-1).reshape(-1, J).mean(0).numpy()

    def per_joint_angle(A: Tensor, B: Tensor) -> np.ndarray:
        return (RAD_TO_DEG * so3.geodesic_angle(A, B)).reshape(-1, J).mean(0).numpy()

    return {
        "position_cm": M_TO_CM * per_joint(p_pred - p_true, 0),
        "velocity_cm_s": M_TO_CM * per_joint(finite_difference(p_pred - p_true, 1, fps), 1),
        "acceleration_cm_s2": M_TO_CM * per_joint(finite_difference(p_pred, 2, fps), 2),
        "gt_acceleration_cm_s2": M_TO_CM * per_joint(finite_difference(p_true, 2, fps), 2),
        "rotation_deg": per_joint_angle(global_to_local_rotations(R_pred), global_to_local_rotations(R_true)),
        "global_rotation_deg": per_joint_angle(R_pred, R_true),
    }


TABLE_ROWS: tuple[tuple[str, ...], ...] = (
    ("position_error_cm", "legs_position_error_cm"),
    ("velocity_error_cm_s", "legs_velocity_error_cm_s"),
    ("acceleration_cm_s2", "legs_acceleration_cm_s2"),
    ("gt_acceleration_cm_s2", "legs_gt_acceleration_cm_s2"),
)


SMOOTHNESS_COLUMNS: tuple[tuple[str, str], ...] = (
    ("acceleration_cm_s2", "acc cm/s2"),
    ("gt_acceleration_cm_s2", "true acc"),
    ("acceleration_ratio", "ratio"),
    ("jitter_km_s3", "jerk km/s3"),
    ("gt_jitter_km_s3", "true jerk"),
    ("jitter_ratio", "ratio"),
)
"""The per-part smoothness table (:func:`hmdlib.evaluation.smoothness.smoothness`'s keys)."""

INTERVAL_COLUMNS: tuple[tuple[str, str], ...] = (
    ("interval_coverage_pct", "coverage %"),
    ("interval_width_cm", "width cm"),
)
"""The per-part interval-coverage table (:func:`hmdlib.evaluation.scoring.interval_metrics`'s keys)."""


def _part_rows(metrics: dict[str, float], columns, header: str) -> tuple[list[str], set[str]]:
    """A table with a row per body part, for the keys ``{part_}{column}`` present; and the keys shown."""
    lines = [f"{header:<26}" + "".join(f"{label:>12}" for _, label in columns)]
    shown: set[str] = set()
    for part in PARTS_AND_ALL:
        prefix = "" if part == "all" else f"{part}_"
        keys = [f"{prefix}{key}" for key, _ in columns]
        lines.append(f"{part:<26}" + "".join(f"{metrics.get(k, float('nan')):>12.3f}" for k in keys))
        shown.update(keys)
    return lines, shown


def format_metrics_table(metrics: dict[str, float], title: str | None = None) -> str:
    """A plain-text table of a metrics dict: the paper's metrics (full body | legs), then the field's, then,
    where the dict has them (:func:`hmdlib.evaluation.evaluate_method`), smoothness per body part
    (prediction vs truth) and the samples' interval coverage per body part."""
    lines = [title] if title else []
    lines.append(f"{'paper (Eqs. 8-12)':<26}{'full body':>12}{'legs':>12}")
    for full, legs in TABLE_ROWS:
        if full in metrics:
            lines.append(f"{full:<26}{metrics[full]:>12.3f}{metrics.get(legs, float('nan')):>12.3f}")
    paired = {k for row in TABLE_ROWS for k in row} | {"num_windows", "num_frames", "num_samples"}
    sections: list[str] = []
    if "upper_body_acceleration_cm_s2" in metrics:
        rows, shown = _part_rows(metrics, SMOOTHNESS_COLUMNS, "smoothness: pred vs true")
        sections += rows
        paired |= shown - set(METRIC_DESCRIPTIONS)
    if "interval_coverage_pct" in metrics:
        level, expected = (
            metrics.get("interval_level_pct", float("nan")),
            metrics["interval_expected_coverage_pct"],
        )
        samples = int(metrics.get("num_samples", 0))
        sections.append(
            f"central {level:.0f} % intervals of {samples} samples per coordinate "
            f"(a calibrated sampler holds {expected:.1f} % of the true coordinates)"
        )
        rows, shown = _part_rows(metrics, INTERVAL_COLUMNS, "interval coverage")
        sections += rows
        paired |= shown | {"interval_level_pct", "interval_expected_coverage_pct"}
    rest = [k for k in metrics if k not in paired]
    if rest:
        lines.append(f"{'field metrics':<26}{'value':>12}")
        lines.extend(f"{k:<26}{metrics[k]:>12.3f}" for k in rest)
    lines += sections
    if "num_windows" in metrics:
        counts = f"{int(metrics['num_windows'])} windows x {int(metrics.get('num_frames', 0))} frames"
        if metrics.get("num_samples", 1) > 1:
            counts += f" x {int(metrics['num_samples'])} samples"
        lines.append(f"({counts})")
    return "\n".join(lines)
