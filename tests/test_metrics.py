"""Metrics on constructed cases with known answers (Eqs. 8-12, MPJPE/MPJVE/MPJRE/jitter)."""

import math

import numpy as np
import pytest
import torch

from hmdlib.evaluation.metrics import (
    METRIC_DESCRIPTIONS,
    evaluate_poses,
    finite_difference,
    format_metrics_table,
    per_joint_errors,
)
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import HEAD, LEGS, forward_kinematics, global_to_local_rotations

FPS = 30.0


def _poses(local: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
    return forward_kinematics(local, root)


def _random_motion(n=3, T=20, seed=0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    local = so3.exp(0.3 * torch.randn(n, T, 22, 3, generator=g, dtype=torch.float64))
    root = torch.cumsum(0.01 * torch.randn(n, T, 3, generator=g, dtype=torch.float64), dim=1)
    return local, root, _poses(local, root)


def _translate(poses: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Add ``offset`` (broadcast to [..., T, 1, 3]) to every joint position."""
    out = poses.clone()
    out[..., :3, 3] = out[..., :3, 3] + offset
    return out


def test_constant_offset_gives_its_norm_as_mpjpe_and_no_velocity_error():
    _, _, target = _random_motion()
    d = torch.tensor([0.03, -0.04, 0.0], dtype=torch.float64)  # 5 cm
    m = evaluate_poses(_translate(target, d), target, fps=FPS)
    for key in ("position_error_cm", "mpjpe_cm", "legs_position_error_cm", "upper_pe_cm", "head_pe_cm"):
        assert m[key] == pytest.approx(5.0, abs=1e-9)
    assert m["velocity_error_cm_s"] == pytest.approx(0.0, abs=1e-8)
    assert m["mpjre_deg"] == pytest.approx(0.0, abs=1e-4)
    assert m["acceleration_cm_s2"] == pytest.approx(m["gt_acceleration_cm_s2"], rel=1e-9)
    assert m["jitter_km_s3"] == pytest.approx(m["gt_jitter_km_s3"], rel=1e-9)


def test_constant_velocity_shift_gives_known_velocity_and_position_errors():
    _, _, target = _random_motion(T=16)
    v = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)  # 60 cm/s drift
    t = torch.arange(16, dtype=torch.float64) / FPS
    pred = _translate(target, t[:, None, None] * v)
    m = evaluate_poses(pred, target, fps=FPS)
    assert m["velocity_error_cm_s"] == pytest.approx(60.0, rel=1e-9)
    assert m["legs_velocity_error_cm_s"] == pytest.approx(60.0, rel=1e-9)
    assert m["position_error_cm"] == pytest.approx(60.0 * float(t.mean()), rel=1e-9)
    # start_frame drops the first frames from the mean
    m5 = evaluate_poses(pred, target, fps=FPS, start_frame=5)
    assert m5["position_error_cm"] == pytest.approx(60.0 * float(t[5:].mean()), rel=1e-9)
    assert m5["velocity_error_cm_s"] == pytest.approx(60.0, rel=1e-9)


@pytest.mark.parametrize("angle_deg", [1.0, 30.0, 170.0])
def test_pure_local_rotation_error_of_known_angle(angle_deg):
    local, root, target = _random_motion()
    axis = torch.nn.functional.normalize(torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64), dim=0)
    delta = so3.exp(math.radians(angle_deg) * axis)
    local_pred = local.clone()
    local_pred[..., 1:, :, :] = local[..., 1:, :, :] @ delta  # every non-root joint off by angle_deg
    m = evaluate_poses(_poses(local_pred, root), target, fps=FPS)
    assert m["mpjre_deg"] == pytest.approx(angle_deg, abs=1e-6)
    assert m["root_rotation_error_deg"] == pytest.approx(0.0, abs=1e-5)
    assert m["root_pe_cm"] == pytest.approx(0.0, abs=1e-9)


def test_mpjre_aa_matches_the_axis_angle_formula_from_identity():
    _, root, _ = _random_motion()
    local_true = so3.identity((3, 20, 22), dtype=torch.float64)
    phi = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    local_pred = local_true.clone()
    local_pred[..., 1:, :, :] = so3.exp(phi)
    m = evaluate_poses(_poses(local_pred, root), _poses(local_true, root), fps=FPS)
    assert m["mpjre_aa_deg"] == pytest.approx(math.degrees(float(phi.abs().mean())), rel=1e-6)
    assert m["mpjre_deg"] == pytest.approx(math.degrees(float(phi.norm())), rel=1e-6)


def _trajectory_poses(p: torch.Tensor) -> torch.Tensor:
    """All joints rigidly carried by a root trajectory p: [N, T, 3]."""
    local = so3.identity(p.shape[:-1] + (22,), dtype=torch.float64)
    return _poses(local, p)


def test_jitter_and_acceleration_of_a_cubic_are_exact():
    t = torch.arange(30, dtype=torch.float64) / FPS
    jerk, acc0 = 50.0, 2.0  # m/s^3, m/s^2 along x
    x = jerk * t**3 / 6
    p = torch.stack([x, torch.zeros_like(t), torch.zeros_like(t)], -1)[None]
    m = evaluate_poses(_trajectory_poses(p), _trajectory_poses(torch.zeros_like(p)), fps=FPS)
    assert m["jitter_km_s3"] == pytest.approx(jerk / 1000, rel=1e-6)
    assert m["gt_jitter_km_s3"] == pytest.approx(0.0, abs=1e-9)
    # the second difference of a quadratic is exact
    p2 = torch.stack([acc0 * t**2 / 2, torch.zeros_like(t), torch.zeros_like(t)], -1)[None]
    m2 = evaluate_poses(_trajectory_poses(p2), _trajectory_poses(p2), fps=FPS)
    assert m2["acceleration_cm_s2"] == pytest.approx(100 * acc0, rel=1e-6)
    assert m2["legs_gt_acceleration_cm_s2"] == pytest.approx(100 * acc0, rel=1e-6)


def test_jitter_of_circular_motion_matches_the_discrete_closed_form():
    A, omega = 0.1, 2 * math.pi * 1.5  # 10 cm radius, 1.5 Hz
    t = torch.arange(60, dtype=torch.float64) / FPS
    p = A * torch.stack([torch.cos(omega * t), torch.sin(omega * t), torch.zeros_like(t)], -1)[None]
    m = evaluate_poses(_trajectory_poses(p), _trajectory_poses(p), fps=FPS)
    # |third difference of exp(i w t)| = (2 sin(w dt / 2))^3, constant along a circle
    expected = A * (2 * math.sin(omega / FPS / 2) * FPS) ** 3
    assert m["gt_jitter_km_s3"] == pytest.approx(expected / 1000, rel=1e-9)
    assert expected == pytest.approx(A * omega**3, rel=0.05)  # close to the continuous A w^3


def test_per_joint_errors_localise_an_error_on_one_joint():
    local, root, target = _random_motion()
    pred = target.clone()
    pred[..., HEAD, 1, 3] += 0.02
    pj = per_joint_errors(pred, target, fps=FPS)
    assert set(pj) >= {"position_cm", "velocity_cm_s", "rotation_deg"}
    assert all(v.shape == (22,) for v in pj.values())
    assert pj["position_cm"][HEAD] == pytest.approx(2.0)
    assert np.delete(pj["position_cm"], HEAD) == pytest.approx(0.0, abs=1e-9)


def test_global_local_consistency_and_legs_set():
    local, root, target = _random_motion()
    pred = target.clone()
    pred[..., list(LEGS), 0, 3] += 0.01  # only the legs move
    m = evaluate_poses(pred, target, fps=FPS)
    assert m["legs_position_error_cm"] == pytest.approx(1.0)
    assert m["position_error_cm"] == pytest.approx(len(LEGS) / 22)
    assert global_to_local_rotations(se3.rotation(target)) == pytest.approx(local)  # sanity of the fixture


def test_keys_are_described_and_batch_shapes_work():
    _, _, target = _random_motion(n=2, T=8)
    m = evaluate_poses(target[0].float(), target[0].float())  # no window axis, float32
    assert m["num_windows"] == 1.0 and m["num_frames"] == 8.0
    assert all(k in METRIC_DESCRIPTIONS for k in m if not k.startswith("num_"))
    assert "position_error_cm" in format_metrics_table(m, title="x")
    m2 = evaluate_poses(target[None], target[None])  # two leading axes
    assert m2["num_windows"] == 2.0


def test_bad_inputs_raise_clear_errors():
    _, _, target = _random_motion(T=8)
    with pytest.raises(ValueError, match="same shape"):
        evaluate_poses(target[:, :5], target)
    with pytest.raises(ValueError, match="shape"):
        evaluate_poses(target[..., :21, :, :], target[..., :21, :, :])
    with pytest.raises(ValueError, match="at least 4 frames"):
        evaluate_poses(target[:, :3], target[:, :3])
    bad = target.clone()
    bad[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        evaluate_poses(bad, target)
    with pytest.raises(ValueError, match="frames"):
        finite_difference(torch.zeros(2, 22, 3), 3, FPS)
