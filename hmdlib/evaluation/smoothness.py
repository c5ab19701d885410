"""Smoothness of joint trajectories: mean acceleration and jerk magnitudes per body part, prediction vs truth.

Positions ``p_t`` of each joint (metres, time on axis -3 of the positions), backward finite differences inside
each window at the data's frame rate (``dt = 1 / fps``; :func:`hmdlib.evaluation.metrics.finite_difference`):

    a_t = (p_t - 2 p_{t-1} + p_{t-2}) fps^2            (from frame 2 on)
    j_t = (p_t - 3 p_{t-1} + 3 p_{t-2} - p_{t-3}) fps^3  (from frame 3 on)

and the means of ``|a_t|`` (cm/s^2) and ``|j_t|`` (km/s^3, AGRoL's jitter) over windows, frames and the joints
of each body part (:mod:`hmdlib.evaluation.body_parts`). A prediction as smooth as real motion has the
truth's values: ratio prediction / truth = 1; above 1 it is jerkier, below 1 smoother than the truth.

Check on an analytic trajectory: a point on a circle of radius r at angular speed w has
``|a| = r w^2`` and ``|j| = r w^3``; its finite differences give exactly ``4 r sin^2(w dt / 2) / dt^2`` and
``8 r sin^3(w dt / 2) / dt^3`` at every frame (tests/evaluation/test_smoothness.py).
"""

from __future__ import annotations

import torch

from hmdlib.evaluation.body_parts import PARTS_AND_ALL, joint_positions, mean_by_body_part
from hmdlib.evaluation.metrics import _check_fps, finite_difference

Tensor = torch.Tensor

__all__ = ["SMOOTHNESS_UNITS", "derivative_magnitudes", "smoothness_by_body_part", "smoothness"]

M_TO_CM = 100.0

SMOOTHNESS_UNITS = {2: ("acceleration_cm_s2", M_TO_CM), 3: ("jitter_km_s3", 1e-3)}
"""Difference order -> (key, factor from m/s^order): acceleration in cm/s^2, jerk (jitter) in km/s^3."""


def _check_frames(name: str, p: Tensor, order: int, start_frame: int) -> None:
    if p.ndim < 3 or p.shape[-1] != 3 or p.shape[-2] != 22:
        raise ValueError(
            f"{name} must have shape (..., T, 22, 4, 4) or (..., T, 22, 3), got {tuple(p.shape)}"
        )
    T = p.shape[-3]
    if T <= order:
        raise ValueError(f"{name}: a difference of order {order} needs more than {order} frames, got T = {T}")
    if not (isinstance(start_frame, int) and 0 <= start_frame < T):
        raise ValueError(f"start_frame must be an integer in [0, {T}), got {start_frame!r}")


def derivative_magnitudes(
    poses: Tensor, order: int, fps: float = 30.0, start_frame: int = 0, name: str = "poses"
) -> Tensor:
    """``|d^order p / dt^order|`` by backward differences, in m/s^order, at frames >= max(order, start_frame).

    poses: shape=[..., T, 22, 4, 4] or [..., T, 22, 3] (metres); order: 2 (acceleration) or 3 (jerk); fps > 0
    -> shape=[..., T - max(order, start_frame), 22].
    """
    if order not in SMOOTHNESS_UNITS:
        raise ValueError(f"order must be 2 (acceleration) or 3 (jerk), got {order!r}")
    fps = _check_fps(fps)
    p = joint_positions(poses, name).to(torch.float64)
    _check_frames(name, p, order, start_frame)
    d = finite_difference(p, order, float(fps), dim=-3)  # entry k is frame k + order
    return torch.linalg.vector_norm(d[..., max(start_frame - order, 0) :, :, :], dim=-1)


def smoothness_by_body_part(
    poses: Tensor, fps: float = 30.0, start_frame: int = 0, name: str = "poses"
) -> dict[str, dict[str, float]]:
    """Mean acceleration (cm/s^2) and jerk (km/s^3) of one set of trajectories, per body part.

    poses: shape=[..., T, 22, 4, 4] or [..., T, 22, 3], T >= 4 -> {part: {"acceleration_cm_s2": .,
    "jitter_km_s3": .}} for the parts of :data:`~hmdlib.evaluation.body_parts.PARTS_AND_ALL`.
    """
    out: dict[str, dict[str, float]] = {part: {} for part in PARTS_AND_ALL}
    for order, (key, factor) in SMOOTHNESS_UNITS.items():
        means = mean_by_body_part(derivative_magnitudes(poses, order, fps, start_frame, name))
        for part, value in means.items():
            out[part][key] = factor * value
    return out


def smoothness(
    predicted: Tensor, target: Tensor, fps: float = 30.0, start_frame: int = 0
) -> dict[str, float]:
    """Smoothness of a prediction beside the truth's, per body part, as flat metric keys.

    predicted: shape=[..., T, 22, 4, 4 | 3] (e.g. [S, N, T, 22, 4, 4] for S samples of N windows);
    target: the same trailing shape [..., T, 22, 4 | 3], leading axes broadcast to predicted's (the truth of
    each window is scored once). For each part, prefix ``""`` for all joints (the keys of
    :func:`~hmdlib.evaluation.metrics.evaluate_poses`, same values) and ``legs_``, ``upper_body_``,
    ``head_and_hands_``: ``acceleration_cm_s2``, ``gt_acceleration_cm_s2``, ``acceleration_ratio``
    (prediction / truth), ``jitter_km_s3``, ``gt_jitter_km_s3``, ``jitter_ratio``.
    """
    tp, tt = joint_positions(predicted, "predicted").shape, joint_positions(target, "target").shape
    if tp[-3:] != tt[-3:]:
        raise ValueError(
            f"predicted and target must have the same T and joints, got {tuple(predicted.shape)} and "
            f"{tuple(target.shape)}"
        )
    if len(tt) > len(tp) or any(
        b not in (1, a) for a, b in zip(tp[len(tp) - len(tt) : -3], tt[:-3], strict=True)
    ):
        raise ValueError(
            f"target's leading axes must broadcast to predicted's (the same windows), got {tuple(target.shape)} "
            f"for predicted {tuple(predicted.shape)}"
        )
    pred = smoothness_by_body_part(predicted, fps, start_frame, "predicted")
    true = smoothness_by_body_part(target, fps, start_frame, "target")
    out: dict[str, float] = {}
    for part in PARTS_AND_ALL:
        prefix = "" if part == "all" else f"{part}_"
        for key in ("acceleration_cm_s2", "jitter_km_s3"):
            out[f"{prefix}{key}"] = pred[part][key]
            out[f"{prefix}gt_{key}"] = true[part][key]
            ratio_key = key.split("_")[0] + "_ratio"
            truth = true[part][key]
            out[f"{prefix}{ratio_key}"] = pred[part][key] / truth if truth > 0 else float("nan")
    return out
