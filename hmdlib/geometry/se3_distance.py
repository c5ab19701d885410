"""The left-invariant distance on SE(3) of the paper, Eqs. (4)-(5).

A left-invariant Riemannian metric on SE(3) is fixed by an inner product on the Lie algebra. With the
block-diagonal ``Sigma = diag(s1^2 I_3, s2^2 I_3)`` of Eq. (5) (tangent order (translation, rotation)), the
body velocity of a curve ``A(s) = (R(s), t(s))`` is ``A^{-1} dA/ds = (R^T t', R^T R')`` and its squared
length is

    |R^T t'|^2 / s1^2 + |R^T R'|^2 / s2^2 = |t'|^2 / s1^2 + |R'|^2 / s2^2,

because rotations preserve norms. The metric is therefore the *product* of the Euclidean metric on R^3
and the bi-invariant metric on SO(3), and its geodesic distance splits (Eq. 4 under Eq. 5):

    d_SE(3)(A, B; Sigma)^2 = ||t_A - t_B||^2 / s1^2 + theta(R_A^T R_B)^2 / s2^2.

Left-invariance: ``gA = (R_g R_A, R_g t_A + t_g)``, so ``||R_g (t_A - t_B)|| = ||t_A - t_B||`` and
``(R_g R_A)^T R_g R_B = R_A^T R_B``. Right-invariance fails: ``A g`` has translation ``R_A t_g + t_A``,
and the translation term becomes ``||(R_A - R_B) t_g + t_A - t_B||``, which depends on ``g``
(see ``tests`` and notebook 02 for a numerical counterexample).

Note that the geodesics of this metric are not the one-parameter subgroups ``A exp(s xi)``: the
"group-log" distance ``|| log(A^{-1} B) ||_Sigma^{-1}`` (:func:`se3_group_log_distance`) is also
left-invariant but does not split, and differs from Eq. (4) by a term that grows with the rotation.
"""

from __future__ import annotations

import torch

from hmdlib.geometry import se3, so3

Tensor = torch.Tensor

SIGMA_TRANSLATION = 0.02
"""Default s1 in metres (the paper's 2 cm)."""
SIGMA_ROTATION = 0.1
"""Default s2 in radians (the paper's 0.1 rad, about 5.7 degrees)."""

__all__ = [
    "SIGMA_TRANSLATION",
    "SIGMA_ROTATION",
    "se3_left_invariant_squared_distance",
    "se3_left_invariant_distance",
    "se3_distance_terms",
    "se3_group_log_distance",
]


def se3_distance_terms(A: Tensor, B: Tensor) -> tuple[Tensor, Tensor]:
    """The two unweighted terms of Eq. (4): ``(||t_A - t_B||^2, theta(R_A^T R_B)^2)``.

    A, B: [..., 4, 4] (broadcast) -> two tensors of shape [...]
    """
    dt = se3.translation(A) - se3.translation(B)
    return (dt * dt).sum(-1), so3.squared_geodesic_angle(se3.rotation(A), se3.rotation(B))


def se3_left_invariant_squared_distance(
    A: Tensor, B: Tensor, sigma_translation: float = SIGMA_TRANSLATION, sigma_rotation: float = SIGMA_ROTATION
) -> Tensor:
    """``d_SE(3)(A, B; Sigma)^2 = ||t_A - t_B||^2 / s1^2 + theta(R_A^T R_B)^2 / s2^2`` (Eqs. 4-5).

    Smooth, with finite gradients everywhere (zero at A = B). A, B: [..., 4, 4] -> [...]
    """
    t2, theta2 = se3_distance_terms(A, B)
    return t2 / sigma_translation**2 + theta2 / sigma_rotation**2


def se3_left_invariant_distance(
    A: Tensor, B: Tensor, sigma_translation: float = SIGMA_TRANSLATION, sigma_rotation: float = SIGMA_ROTATION
) -> Tensor:
    """Square root of :func:`se3_left_invariant_squared_distance`. A, B: [..., 4, 4] -> [...]"""
    return torch.sqrt(se3_left_invariant_squared_distance(A, B, sigma_translation, sigma_rotation))


def se3_group_log_distance(
    A: Tensor, B: Tensor, sigma_translation: float = SIGMA_TRANSLATION, sigma_rotation: float = SIGMA_ROTATION
) -> Tensor:
    """``sqrt(xi^T Sigma^{-1} xi)`` with ``xi = log(A^{-1} B)``: left-invariant, but not Eq. (4).

    For comparison only. A, B: [..., 4, 4] -> [...]
    """
    xi = se3.log(se3.inverse(A) @ B)
    rho, phi = xi[..., :3], xi[..., 3:]
    return torch.sqrt((rho * rho).sum(-1) / sigma_translation**2 + (phi * phi).sum(-1) / sigma_rotation**2)
