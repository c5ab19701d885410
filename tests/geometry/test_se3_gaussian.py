"""The concentrated Gaussian on SO(3) / SE(3): normaliser, limits, exact sampler, total mass 1.

Statistical tests use fixed seeds (deterministic) and state their tolerances: Monte Carlo estimates must lie
within 4 standard errors (estimated from the same samples), K-S p-values above 1e-3.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats
from scipy.spatial.transform import Rotation

from hmdlib.geometry import (
    SE3ConcentratedGaussian,
    SO3ConcentratedGaussian,
    se3,
    se3_left_invariant_squared_distance,
    so3,
    so3_concentrated_log_normalizer,
    so3_tangent_gaussian_log_normalizer,
)
from hmdlib.geometry.se3_gaussian import so3_concentrated_angle_log_density


def _quad_log_z(s: float) -> float:
    """Independent oracle: adaptive quadrature of (1/pi) ∫ exp(-t^2/2s^2) 2 sin^2(t/2) dt on [0, pi]."""

    def f(t):
        return math.exp(-t * t / (2 * s * s)) * 2.0 * math.sin(t / 2) ** 2 / math.pi

    value, _ = integrate.quad(f, 0.0, min(math.pi, 40 * s), epsabs=0.0, epsrel=1e-12, limit=200)
    return math.log(value)


def test_log_normalizer_paper_value():
    assert round(float(so3_concentrated_log_normalizer(0.1)), 3) == -8.522


@pytest.mark.parametrize("s", [1e-3, 0.003, 0.03, 0.1, 0.5, 2.0, 10.0])
def test_log_normalizer_against_quad(s):
    assert float(so3_concentrated_log_normalizer(s)) == pytest.approx(_quad_log_z(s), abs=1e-10)


def test_log_normalizer_batched_and_errors():
    out = so3_concentrated_log_normalizer(torch.tensor([[0.1, 0.5], [1.0, 2.0]], dtype=torch.float64))
    assert out.shape == (2, 2) and out.dtype == torch.float64
    assert float(out[0, 0]) == pytest.approx(float(so3_concentrated_log_normalizer(0.1)), abs=1e-12)
    with pytest.raises(ValueError, match="positive"):
        so3_concentrated_log_normalizer(0.0)
    with pytest.raises(ValueError, match="positive"):
        SE3ConcentratedGaussian(se3.identity(), sigma_translation=-1.0)
    with pytest.raises(ValueError, match=r"\[\.\.\., 4, 4\]"):
        SE3ConcentratedGaussian(torch.eye(3))


@pytest.mark.parametrize("s, n", [(0.1, 2_000_000), (0.5, 200_000)])
def test_log_normalizer_against_haar_monte_carlo(s, n):
    """Z_R = E[exp(-theta^2 / 2 s^2)] for Haar-uniform rotations (scipy's sampler, independent of ours)."""
    theta = Rotation.random(n, random_state=np.random.default_rng(13)).magnitude()
    w = np.exp(-(theta**2) / (2 * s * s))
    z, se = w.mean(), w.std(ddof=1) / math.sqrt(n)
    assert se / z < 0.05  # the test has power
    assert abs(z - math.exp(float(so3_concentrated_log_normalizer(s)))) < 4 * se


def test_tangent_gaussian_limit():
    sigmas = [3.0, 1.0, 0.3, 0.1, 0.03, 0.01, 0.003]
    gap = [float(so3_tangent_gaussian_log_normalizer(s) - so3_concentrated_log_normalizer(s)) for s in sigmas]
    # converges as s2 -> 0: the gap is O(s2^2) (relative error of 1 - cos ~ theta^2 / 2)
    assert all(a > b > 0 for a, b in zip(gap, gap[1:], strict=False))
    assert gap[-1] < 1e-5
    assert gap[3] == pytest.approx(0.25 * 0.1**2, rel=0.05)  # leading term s2^2 / 4
    # diverges as s2 grows: the tangent "normaliser" exceeds 1 (Z_R <= 1 always, Haar has mass 1)
    assert float(so3_tangent_gaussian_log_normalizer(10.0)) > 5.0
    assert float(so3_concentrated_log_normalizer(10.0)) < 0.0


def _angle_cdf(s: float):
    """CDF of the angle density by numerical integration, on a fine grid, interpolated."""
    grid = np.linspace(0.0, math.pi, 20001)
    dens = np.exp(so3_concentrated_angle_log_density(torch.as_tensor(grid[1:]), s).numpy())
    cdf = np.concatenate([[0.0], integrate.cumulative_trapezoid(np.concatenate([[0.0], dens]), grid)])
    assert cdf[-1] == pytest.approx(1.0, abs=1e-6)  # the angle density is normalised
    return lambda t: np.interp(t, grid, cdf)


@pytest.mark.parametrize("s", [0.1, 1.0, 3.0])  # 3.0 exercises the Haar-angle proposal
def test_sampler_angle_distribution_ks(s):
    mean = so3.exp(torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64))
    dist = SO3ConcentratedGaussian(mean, s)
    R = dist.sample((20000,), generator=torch.Generator().manual_seed(14))
    assert R.shape == (20000, 3, 3) and R.dtype == torch.float64
    theta = so3.geodesic_angle(mean, R).numpy()
    assert stats.kstest(theta, _angle_cdf(s)).pvalue > 1e-3


def test_sampler_mean_direction_and_isotropy():
    mean = so3.exp(torch.tensor([1.0, 0.5, -0.2], dtype=torch.float64))
    s, n = 0.1, 20000
    R = SO3ConcentratedGaussian(mean, s).sample((n,), generator=torch.Generator().manual_seed(15))
    phi = so3.log(mean.T @ R)  # body-frame deviations
    # isotropic, zero-mean: per-axis mean within 4 SE, per-axis second moment matches E[theta^2] / 3
    se = phi.std(0) / math.sqrt(n)
    assert torch.all(phi.mean(0).abs() < 4 * se)
    cov = (phi.T @ phi / n).numpy()
    assert np.allclose(np.diag(cov), cov.trace() / 3, rtol=0.05)
    assert np.all(np.abs(cov - np.diag(np.diag(cov))) < 0.05 * cov.trace() / 3)
    # the projected arithmetic mean of the samples is the mean rotation
    chordal_mean = so3.project_to_so3(R.mean(0))
    assert float(so3.geodesic_angle(chordal_mean, mean)) < 4 * s / math.sqrt(n) * math.sqrt(3)


def test_se3_sample_shapes_and_translation_moments():
    gen = torch.Generator().manual_seed(16)
    mean = se3.exp(torch.randn(2, 3, 6, dtype=torch.float64, generator=gen)).to(torch.float32)
    dist = SE3ConcentratedGaussian(mean, 0.05, 0.2)
    P = dist.sample((4000,), generator=gen)
    assert P.shape == (4000, 2, 3, 4, 4) and P.dtype == torch.float32
    dt = (se3.translation(P) - se3.translation(mean)).double()
    assert torch.all(dt.mean(0).abs() < 4 * 0.05 / math.sqrt(4000))
    assert torch.allclose(dt.std(0), torch.full_like(dt.std(0), 0.05), rtol=0.06)
    lp = dist.log_prob(P)
    assert lp.shape == (4000, 2, 3)
    ref = -0.5 * se3_left_invariant_squared_distance(mean, P, 0.05, 0.2) - dist.log_normalizer
    torch.testing.assert_close(lp, ref, atol=1e-3, rtol=1e-5)


def _tangent_proposal_log_q(phi: torch.Tensor, s_q: float) -> torch.Tensor:
    """Log density w.r.t. normalised Haar of R = exp(phi), phi ~ N(0, s_q^2 I) truncated to |phi| < pi.

    Haar measure in exponential coordinates: d mu = 2 (1 - cos theta) / theta^2 d^3 phi / (8 pi^2).
    """
    theta = torch.linalg.vector_norm(phi, dim=-1)
    log_normal = -(theta**2) / (2 * s_q**2) - 1.5 * math.log(2 * math.pi * s_q**2)
    log_trunc = math.log(stats.chi.cdf(math.pi / s_q, 3))
    half_sinc = torch.sinc(theta / (2 * math.pi))
    return log_normal - log_trunc + math.log(8 * math.pi**2) - 2 * torch.log(half_sinc)


@pytest.mark.parametrize("s1, s2", [(0.02, 0.1), (0.3, 1.0)])
def test_se3_density_integrates_to_one(s1, s2):
    """Importance sampling, E_q[p / q] = 1, with a wider tangent-Gaussian proposal (independent of the sampler)."""
    gen = torch.Generator().manual_seed(17)
    n = 60_000
    mean = se3.exp(torch.tensor([0.1, 1.0, -0.5, 0.4, -0.3, 2.0], dtype=torch.float64))
    s1q, s2q = 1.5 * s1, 1.5 * s2
    phi = s2q * torch.randn(2 * n, 3, dtype=torch.float64, generator=gen)
    phi = phi[torch.linalg.vector_norm(phi, dim=-1) < math.pi][:n]
    dt = s1q * torch.randn(n, 3, dtype=torch.float64, generator=gen)
    P = se3.from_rotation_translation(se3.rotation(mean) @ so3.exp(phi), se3.translation(mean) + dt)
    log_q = (
        _tangent_proposal_log_q(phi, s2q)
        - (dt * dt).sum(-1) / (2 * s1q**2)
        - 1.5 * math.log(2 * math.pi * s1q**2)
    )
    w = torch.exp(SE3ConcentratedGaussian(mean, s1, s2).log_prob(P) - log_q)
    est, se = float(w.mean()), float(w.std() / math.sqrt(n))
    assert se < 0.01
    assert abs(est - 1.0) < 4 * se
