"""The concentrated Gaussian on SE(3) behind the paper's likelihood, as a proper density.

The per-joint likelihood is ``p(P | mu) ∝ exp(-d_SE(3)(mu, P; Sigma)^2 / 2)`` (Eqs. 4-5). Because the
squared distance splits (:mod:`hmdlib.geometry.se3_distance`), so does the density:

    p(P | mu) = N(t_P; t_mu, s1^2 I_3) * f(R_P; R_mu, s2),

* the translation part is an exact Gaussian on R^3 (Lebesgue measure);
* the rotation part is the *concentrated Gaussian on SO(3)*, a density with respect to the Haar measure
  normalised to total mass 1,

      f(R; R_mu, s2) = exp(-theta(R_mu^T R)^2 / (2 s2^2)) / Z_R(s2),
      Z_R(s2) = (1/pi) ∫_0^pi exp(-theta^2 / (2 s2^2)) (1 - cos theta) d theta,

  since under the normalised Haar measure the angle of a uniform rotation has density
  ``(1 - cos theta) / pi`` on [0, pi]. For s2 = 0.1 rad, ``log Z_R = -8.522``.

Small-s2 limit: with ``1 - cos theta ≈ theta^2 / 2`` and the upper limit sent to infinity,
``Z_R ≈ (2 pi s2^2)^{3/2} / (8 pi^2)``: the tangent-space Gaussian ``N(phi; 0, s2^2 I_3)`` in exponential
coordinates, divided by ``8 pi^2``, the volume of SO(3) in those coordinates.

Samples are exact: ``R = R_mu exp(theta u)`` with ``u`` uniform on the sphere and ``theta`` drawn by
rejection from the proposal ``theta ~ s2 * chi_3`` truncated to [0, pi], whose density ∝ theta^2 exp(...)
dominates the target since ``1 - cos theta <= theta^2 / 2``; acceptance is ``2 (1 - cos theta) / theta^2``,
at least 0.405. For wide densities (s2 above about 2.3 rad, where the truncation would waste most
proposals) the proposal is the angle of a Haar-uniform rotation, accepted with ``exp(-theta^2 / 2 s2^2)``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hmdlib.errors import GeometryError
from hmdlib.geometry import se3, so3
from hmdlib.geometry.se3_distance import SIGMA_ROTATION, SIGMA_TRANSLATION

Tensor = torch.Tensor

__all__ = [
    "so3_concentrated_log_normalizer",
    "so3_tangent_gaussian_log_normalizer",
    "so3_concentrated_angle_log_density",
    "SO3ConcentratedGaussian",
    "SE3ConcentratedGaussian",
]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(400)


def so3_concentrated_log_normalizer(sigma_rotation: float | Tensor) -> Tensor:
    """``log Z_R(s2)``, ``Z_R = (1/pi) ∫_0^pi exp(-theta^2 / 2 s2^2) (1 - cos theta) d theta``, in float64.

    400-point Gauss-Legendre quadrature on ``[0, min(pi, 20 s2)]`` (the integrand beyond ``20 s2`` is below
    ``e^-200`` of its peak), with ``1 - cos = 2 sin^2(theta/2)`` and a log-sum-exp over the nodes, so it is
    accurate to ~1e-13 (relative to Z_R) for any s2 > 0, including s2 << 0.01 where the tangent-Gaussian
    limit takes over.

    sigma_rotation: float or shape=[...] (positive) -> float64 tensor of shape [...]
    """
    s = torch.as_tensor(sigma_rotation, dtype=torch.float64)
    if not bool(torch.all(s > 0)):
        raise GeometryError(f"sigma_rotation must be positive, got {sigma_rotation}")
    s = s[..., None]
    upper = torch.clamp(20.0 * s, max=math.pi)
    nodes = torch.as_tensor(_GL_NODES, dtype=torch.float64)
    weights = torch.as_tensor(_GL_WEIGHTS, dtype=torch.float64)
    theta = (nodes + 1.0) * (upper / 2.0)
    log_w = torch.log(weights) + torch.log(upper / 2.0)
    log_one_minus_cos = math.log(2.0) + 2.0 * torch.log(torch.sin(theta / 2.0))
    log_terms = -(theta**2) / (2.0 * s**2) + log_one_minus_cos + log_w
    return torch.logsumexp(log_terms, -1) - math.log(math.pi)


def so3_tangent_gaussian_log_normalizer(sigma_rotation: float | Tensor) -> Tensor:
    """Small-s2 limit of ``log Z_R``: ``log((2 pi s2^2)^{3/2} / (8 pi^2))``. [...] -> [...] float64"""
    s = torch.as_tensor(sigma_rotation, dtype=torch.float64)
    return 1.5 * torch.log(2.0 * math.pi * s**2) - math.log(8.0 * math.pi**2)


def so3_concentrated_angle_log_density(theta: Tensor, sigma_rotation: float) -> Tensor:
    """Log density of the rotation angle theta in [0, pi] under f: ``log((1-cos)/pi) - theta^2/2s^2 - log Z_R``.

    theta: [...] -> [...]
    """
    log_z = so3_concentrated_log_normalizer(sigma_rotation).to(theta.dtype)
    return torch.log((1.0 - torch.cos(theta)) / math.pi) - theta**2 / (2.0 * sigma_rotation**2) - log_z


def _chi3_envelope_mass(sigma: float) -> float:
    """``(1/2pi) ∫_0^pi theta^2 exp(-theta^2 / 2 s^2) d theta``: the mass of the s*chi_3 envelope.

    The rejection sampler's acceptance rate is ``Z_R / (this)`` with the s*chi_3 proposal and ``Z_R``
    with the Haar-angle proposal; the sampler uses the proposal with the smaller envelope.
    """
    a = math.pi / sigma
    return (
        sigma**3
        * (math.sqrt(math.pi / 2.0) * math.erf(a / math.sqrt(2.0)) - a * math.exp(-a * a / 2.0))
        / (2.0 * math.pi)
    )


def _sample_angle(n: int, sigma: float, generator: torch.Generator | None, dtype) -> Tensor:
    """n exact draws of theta from ``(1 - cos theta) exp(-theta^2 / 2 s^2)`` on [0, pi], by rejection.

    Proposal: ``s * chi_3`` truncated to [0, pi] (acceptance ``2 (1 - cos theta) / theta^2``) for
    concentrated densities, the angle of a Haar-uniform rotation (acceptance ``exp(-theta^2 / 2 s^2)``) for
    wide ones, whichever accepts more.
    """
    use_haar = _chi3_envelope_mass(sigma) > 1.0
    chunks, count = [], 0
    while count < n:
        m = max(2 * (n - count), 64)
        if use_haar:
            q = torch.randn(m, 4, generator=generator, dtype=torch.float64)
            theta = 2.0 * torch.atan2(torch.linalg.vector_norm(q[:, :3], dim=-1), q[:, 3].abs())
            accept_prob = torch.exp(-(theta**2) / (2.0 * sigma**2))
        else:
            theta = sigma * torch.linalg.vector_norm(
                torch.randn(m, 3, generator=generator, dtype=torch.float64), dim=-1
            )
            half_sinc = torch.sinc(theta / (2.0 * math.pi))  # sin(theta/2) / (theta/2), 1 at 0
            accept_prob = (half_sinc * half_sinc) * (theta <= math.pi)
        u = torch.rand(m, generator=generator, dtype=torch.float64)
        keep = theta[u < accept_prob]
        chunks.append(keep)
        count += keep.numel()
    return torch.cat(chunks)[:n].to(dtype)


def _uniform_unit_vectors(n: int, generator: torch.Generator | None, dtype) -> Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return (v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)).to(dtype)


class SO3ConcentratedGaussian:
    """Concentrated Gaussian on SO(3): density ``exp(-theta(R_mu^T R)^2 / 2 s2^2) / Z_R(s2)`` w.r.t. Haar (mass 1).

    mean: shape=[..., 3, 3]; sigma_rotation: s2 in radians.
    """

    def __init__(self, mean: Tensor, sigma_rotation: float = SIGMA_ROTATION):
        if sigma_rotation <= 0:
            raise GeometryError(f"sigma_rotation must be positive, got {sigma_rotation}")
        if mean.shape[-2:] != (3, 3):
            raise GeometryError(f"mean must have shape [..., 3, 3], got {tuple(mean.shape)}")
        self.mean = mean
        self.sigma_rotation = float(sigma_rotation)
        self.log_normalizer = float(so3_concentrated_log_normalizer(self.sigma_rotation))

    @property
    def batch_shape(self) -> torch.Size:
        return self.mean.shape[:-2]

    def log_prob(self, R: Tensor) -> Tensor:
        """R: [..., 3, 3] (broadcast with the mean) -> [...]"""
        theta2 = so3.squared_geodesic_angle(self.mean, R)
        return -theta2 / (2.0 * self.sigma_rotation**2) - self.log_normalizer

    def tangent_gaussian_log_prob(self, R: Tensor) -> Tensor:
        """The small-s2 approximation: same exponent, normaliser ``(2 pi s2^2)^{3/2} / 8 pi^2``."""
        theta2 = so3.squared_geodesic_angle(self.mean, R)
        return -theta2 / (2.0 * self.sigma_rotation**2) - float(
            so3_tangent_gaussian_log_normalizer(self.sigma_rotation)
        )

    def sample(self, sample_shape: tuple[int, ...] = (), generator: torch.Generator | None = None) -> Tensor:
        """Exact samples ``R_mu exp(theta u)``, shape=[*sample_shape, *batch_shape, 3, 3]."""
        shape = (*sample_shape, *self.batch_shape)
        n = math.prod(shape)
        theta = _sample_angle(n, self.sigma_rotation, generator, self.mean.dtype)
        axis = _uniform_unit_vectors(n, generator, self.mean.dtype)
        delta = so3.exp((theta[:, None] * axis).reshape(*shape, 3).to(self.mean.device))
        return self.mean @ delta


class SE3ConcentratedGaussian:
    """The paper's per-joint likelihood as a density: ``N(t; t_mu, s1^2 I) f(R; R_mu, s2)``.

    ``log_prob(P) = -d_SE(3)(mu, P)^2 / 2 - 3/2 log(2 pi s1^2) - log Z_R(s2)`` with respect to Lebesgue
    measure on R^3 times the normalised Haar measure on SO(3).

    mean: shape=[..., 4, 4]; sigma_translation s1 in metres, sigma_rotation s2 in radians.
    """

    def __init__(
        self,
        mean: Tensor,
        sigma_translation: float = SIGMA_TRANSLATION,
        sigma_rotation: float = SIGMA_ROTATION,
    ):
        if sigma_translation <= 0:
            raise GeometryError(f"sigma_translation must be positive, got {sigma_translation}")
        if mean.shape[-2:] != (4, 4):
            raise GeometryError(f"mean must have shape [..., 4, 4], got {tuple(mean.shape)}")
        self.mean = mean
        self.sigma_translation = float(sigma_translation)
        self.rotation = SO3ConcentratedGaussian(se3.rotation(mean), sigma_rotation)
        self.sigma_rotation = self.rotation.sigma_rotation
        self.log_normalizer = (
            1.5 * math.log(2.0 * math.pi * self.sigma_translation**2) + self.rotation.log_normalizer
        )

    @property
    def batch_shape(self) -> torch.Size:
        return self.mean.shape[:-2]

    def translation_log_prob(self, P: Tensor) -> Tensor:
        """Exact Gaussian log density of the translation. P: [..., 4, 4] -> [...]"""
        dt = se3.translation(P) - se3.translation(self.mean)
        return -(dt * dt).sum(-1) / (2.0 * self.sigma_translation**2) - 1.5 * math.log(
            2.0 * math.pi * self.sigma_translation**2
        )

    def log_prob(self, P: Tensor) -> Tensor:
        """P: [..., 4, 4] (broadcast with the mean) -> [...]"""
        return self.translation_log_prob(P) + self.rotation.log_prob(se3.rotation(P))

    def sample(self, sample_shape: tuple[int, ...] = (), generator: torch.Generator | None = None) -> Tensor:
        """Exact samples, shape=[*sample_shape, *batch_shape, 4, 4]."""
        R = self.rotation.sample(sample_shape, generator)
        shape = (*sample_shape, *self.batch_shape, 3)
        noise = torch.randn(shape, generator=generator, dtype=torch.float64).to(self.mean)
        return se3.from_rotation_translation(R, se3.translation(self.mean) + self.sigma_translation * noise)
