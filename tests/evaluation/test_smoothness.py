"""Smoothness per body part on analytic trajectories: uniform circular motion (|a| = r w^2, |j| = r w^3, and
the finite differences' exact values), a sinusoid (mean |a| = 2/pi A w^2 over whole periods), the ratio of
prediction to truth, agreement with evaluate_poses, and bad input."""

import math

import pytest
import torch

from hmdlib.evaluation.body_parts import PARTS_AND_ALL
from hmdlib.evaluation.metrics import evaluate_poses
from hmdlib.evaluation.smoothness import derivative_magnitudes, smoothness, smoothness_by_body_part
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import LEGS

FPS = 30.0
DT = 1.0 / FPS


def _circles(radius: torch.Tensor, omega: float, T: int, n: int = 2) -> torch.Tensor:
    """Joint j on a horizontal circle of radius radius[j] (metres) at angular speed omega: (n, T, 22, 3)."""
    t = torch.arange(T, dtype=torch.float64) * DT
    phase = torch.linspace(0.0, 2.0, n, dtype=torch.float64)[:, None] + omega * t  # (n, T)
    x, z = torch.cos(phase)[..., None] * radius, torch.sin(phase)[..., None] * radius
    y = torch.full_like(x, 1.0)
    return torch.stack([x, y, z], -1)


def test_circular_motion_has_the_exact_discrete_acceleration_and_jerk_at_every_frame():
    r, w = 0.3, 2 * math.pi * 1.5  # 30 cm, 1.5 turns per second
    p = _circles(torch.full((22,), r, dtype=torch.float64), w, T=40)
    acc = derivative_magnitudes(p, 2, FPS)
    jerk = derivative_magnitudes(p, 3, FPS)
    assert acc.shape == (2, 38, 22) and jerk.shape == (2, 37, 22)
    s = math.sin(w * DT / 2)
    assert torch.allclose(acc, torch.full_like(acc, 4 * r * s**2 / DT**2), rtol=1e-9)
    assert torch.allclose(jerk, torch.full_like(jerk, 8 * r * s**3 / DT**3), rtol=1e-9)
    # and the continuous values r w^2, r w^3 to O((w dt)^2): 2.0 % and 3.1 % low at w dt = 0.31
    part = smoothness_by_body_part(p, FPS)["all"]
    assert part["acceleration_cm_s2"] == pytest.approx(100 * r * w**2, rel=(w * DT) ** 2 / 12 * 1.01)
    assert part["jitter_km_s3"] == pytest.approx(1e-3 * r * w**3, rel=(w * DT) ** 2 / 8 * 1.01)
    assert part["acceleration_cm_s2"] < 100 * r * w**2


def test_a_sinusoid_has_mean_acceleration_two_over_pi_a_w_squared():
    A, w = 0.1, 2 * math.pi * 0.5  # 10 cm amplitude, 2 s period: 300 frames = 5 whole periods
    t = torch.arange(302, dtype=torch.float64) * DT
    p = torch.zeros(1, 302, 22, 3, dtype=torch.float64)
    p[..., 0] = (A * torch.sin(w * t))[None, :, None]
    acc = derivative_magnitudes(p, 2, FPS)[0, :, 0]  # frames 2..301
    # exact: (p_t - 2 p_{t-1} + p_{t-2}) / dt^2 = -4 A sin^2(w dt / 2) sin(w t_{t-1}) / dt^2
    exact = 4 * A * math.sin(w * DT / 2) ** 2 / DT**2 * torch.sin(w * t[1:-1]).abs()
    assert torch.allclose(acc, exact, atol=1e-9)
    mean = smoothness_by_body_part(p[:, 2:], FPS)["legs"]["acceleration_cm_s2"]  # 300 frames, 298 differences
    assert mean == pytest.approx(100 * 2 / math.pi * A * w**2, rel=0.01)


def test_each_part_is_measured_on_its_own_joints_and_the_ratio_is_prediction_over_truth():
    radius = torch.full((22,), 0.1, dtype=torch.float64)
    radius[list(LEGS)] = 0.4
    truth = _circles(radius, 3.0, T=30)
    predicted = _circles(2.0 * radius, 3.0, T=30)  # twice the radius: twice the acceleration and jerk
    m = smoothness(predicted, truth, FPS)
    s = math.sin(3.0 * DT / 2)
    assert m["legs_gt_acceleration_cm_s2"] == pytest.approx(100 * 4 * 0.4 * s**2 / DT**2, rel=1e-9)
    assert m["upper_body_gt_acceleration_cm_s2"] == pytest.approx(100 * 4 * 0.1 * s**2 / DT**2, rel=1e-9)
    assert m["head_and_hands_gt_jitter_km_s3"] == pytest.approx(1e-3 * 8 * 0.1 * s**3 / DT**3, rel=1e-9)
    mean_radius = float(radius.mean())
    assert m["gt_acceleration_cm_s2"] == pytest.approx(100 * 4 * mean_radius * s**2 / DT**2, rel=1e-9)
    for part in PARTS_AND_ALL:
        prefix = "" if part == "all" else f"{part}_"
        assert m[f"{prefix}acceleration_ratio"] == pytest.approx(2.0, rel=1e-9)
        assert m[f"{prefix}jitter_ratio"] == pytest.approx(2.0, rel=1e-9)
    # a prediction with frame-to-frame noise is jerkier than the truth
    g = torch.Generator().manual_seed(0)
    noisy = truth + 0.005 * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    assert smoothness(noisy, truth, FPS)["acceleration_ratio"] > 5


def _random_poses(n=2, T=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = so3.exp(0.3 * torch.randn(n, T, 22, 3, generator=g, dtype=torch.float64))
    t = torch.cumsum(0.01 * torch.randn(n, T, 22, 3, generator=g, dtype=torch.float64), dim=1)
    return se3.from_rotation_translation(R, t)


@pytest.mark.parametrize("start_frame", [0, 5])
def test_all_joints_and_legs_agree_with_evaluate_poses(start_frame):
    predicted, target = _random_poses(seed=1), _random_poses(seed=2)
    m = smoothness(predicted, target, FPS, start_frame=start_frame)
    e = evaluate_poses(predicted, target, FPS, start_frame=start_frame)
    for key in ("acceleration_cm_s2", "gt_acceleration_cm_s2", "legs_acceleration_cm_s2", "jitter_km_s3"):
        assert m[key] == pytest.approx(e[key], rel=1e-12), key
    assert m["legs_gt_acceleration_cm_s2"] == pytest.approx(e["legs_gt_acceleration_cm_s2"], rel=1e-12)


def test_samples_are_scored_against_the_truth_of_their_window():
    """predicted [S, N, T, 22, .] with target [N, T, 22, .]: the truth counts once, as if expanded."""
    target = _random_poses(n=3, seed=3)
    samples = torch.stack([_random_poses(n=3, seed=4 + s) for s in range(4)])
    a = smoothness(samples, target, FPS)
    b = smoothness(samples, target.expand_as(samples), FPS)
    assert a == pytest.approx(b, rel=1e-12)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda p: derivative_magnitudes(p, 1), "order must be 2"),
        (lambda p: derivative_magnitudes(p, 2, fps=0.0), "fps must be positive"),
        (lambda p: derivative_magnitudes(p[:, :3], 3), "more than 3 frames"),
        (
            lambda p: derivative_magnitudes(p, 2, start_frame=20),
            r"start_frame must be an integer in \[0, 20\)",
        ),
        (lambda p: derivative_magnitudes(p[:, :, :21], 2), r"\(\.\.\., T, 22, 4, 4\)"),
        (lambda p: smoothness(p, p[:, :10]), "same T"),
        (lambda p: smoothness(p * float("nan"), p), "predicted contains NaN"),
        (lambda p: smoothness_by_body_part(p[..., :2]), "poses must have shape"),
    ],
)
def test_bad_input_is_named(call, message):
    p = _random_poses()
    with pytest.raises(ValueError, match=message):
        call(p)
