"""The rigid-motion group SE(3), batched over any leading shape.

Conventions (stated once, see README "Conventions"):

* An element is a homogeneous matrix ``T = [[R, t], [0, 1]]`` of shape ``(..., 4, 4)``; ``T @ p`` maps a
  point from the local frame to the parent (world) frame. Metres and radians.
* A tangent vector is ``xi = (rho, phi)`` of shape ``(..., 6)``: **translation first, rotation second**
  (as jaxlie and manif). ``exp(xi) = expm(hat(xi))``.
* Perturbations are on the right: ``T (+) xi = T @ exp(xi)``, ``B (-) A = log(A^{-1} B)``.
* ``adjoint(T)`` is the 6x6 matrix with ``T exp(xi) T^{-1} = exp(adjoint(T) @ xi)``, for the (rho, phi) order
  ``[[R, hat(t) R], [0, R]]``.
* A pose as model features is 12 numbers ``[t (3), R row-major (9)]`` (:func:`to_features`).
"""

from __future__ import annotations

import torch

from hmdlib.errors import GeometryError
from hmdlib.geometry import so3

Tensor = torch.Tensor

__all__ = [
    "from_rotation_translation",
    "rotation",
    "translation",
    "identity",
    "hat",
    "vee",
    "exp",
    "log",
    "compose",
    "inverse",
    "act",
    "adjoint",
    "so3_left_jacobian",
    "so3_left_jacobian_inverse",
    "to_features",
    "from_features",
]


def from_rotation_translation(R: Tensor, t: Tensor) -> Tensor:
    """Assemble ``[[R, t], [0, 1]]``. R: [..., 3, 3], t: [..., 3] (broadcast) -> [..., 4, 4]"""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*batch, 3, 3)
    t = t.expand(*batch, 3)
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(*batch, 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def rotation(T: Tensor) -> Tensor:
    """Rotation block. [..., 4, 4] -> [..., 3, 3]"""
    return T[..., :3, :3]


def translation(T: Tensor) -> Tensor:
    """Translation column. [..., 4, 4] -> [..., 3]"""
    return T[..., :3, 3]


def identity(batch_shape: tuple[int, ...] = (), dtype=None, device=None) -> Tensor:
    """Identity elements, shape=[*batch_shape, 4, 4]."""
    return torch.eye(4, dtype=dtype, device=device).expand(*batch_shape, 4, 4).clone()


def hat(xi: Tensor) -> Tensor:
    """``[[hat(phi), rho], [0, 0]]``. xi = (rho, phi): [..., 6] -> [..., 4, 4]"""
    rho, phi = xi[..., :3], xi[..., 3:]
    top = torch.cat([so3.hat(phi), rho[..., None]], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], -2)


def vee(X: Tensor) -> Tensor:
    """Inverse of :func:`hat`. [..., 4, 4] -> [..., 6]"""
    return torch.cat([X[..., :3, 3], so3.vee(X[..., :3, :3])], -1)


def _left_jacobian_coefficients(theta2: Tensor) -> tuple[Tensor, Tensor]:
    """b = (1 - cos theta)/theta^2 and c = (theta - sin theta)/theta^3, NaN-safe."""
    small = theta2 < so3.small_angle_threshold(theta2.dtype)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # 1 - cos(theta) = 2 sin^2(theta/2): b multiplies hat(phi) (size theta), so its relative error must be ~eps
    half_sin = torch.sin(0.5 * theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, 2.0 * half_sin * half_sin / theta2_safe)
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (theta2_safe * theta))
    return b, c


def so3_left_jacobian(phi: Tensor) -> Tensor:
    """``V(phi) = I + b hat(phi) + c hat(phi)^2``, so that ``exp(rho, phi)`` has translation ``V rho``.

    phi: [..., 3] -> [..., 3, 3]
    """
    b, c = _left_jacobian_coefficients((phi * phi).sum(-1))
    K = so3.hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def so3_left_jacobian_inverse(phi: Tensor) -> Tensor:
    """``V(phi)^{-1} = I - hat(phi)/2 + e hat(phi)^2``, ``e = (1 - (theta/2) cot(theta/2)) / theta^2``.

    (``(theta/2) cot(theta/2) = theta sin(theta) / (2 (1 - cos theta))``; the half-angle form avoids the
    cancellation in ``1 - cos``, and the remaining error of ``e`` is ~eps/theta^2, harmless since ``e``
    multiplies ``hat(phi)^2``.) Series ``e = 1/12 + theta^2/720`` near 0. Singular as theta -> 2 pi, never
    reached for theta <= pi.
    phi: [..., 3] -> [..., 3, 3]
    """
    theta2 = (phi * phi).sum(-1)
    small = theta2 < so3.small_angle_threshold(theta2.dtype)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    half = 0.5 * torch.sqrt(theta2_safe)
    e = torch.where(
        small, 1.0 / 12.0 + theta2 / 720.0, (1.0 - half * torch.cos(half) / torch.sin(half)) / theta2_safe
    )
    K = so3.hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - 0.5 * K + e[..., None, None] * (K @ K)


def exp(xi: Tensor) -> Tensor:
    """Closed-form group exponential ``[[exp(phi), V(phi) rho], [0, 1]]``. [..., 6] -> [..., 4, 4]"""
    rho, phi = xi[..., :3], xi[..., 3:]
    R = so3.exp(phi)
    t = (so3_left_jacobian(phi) @ rho[..., None])[..., 0]
    return from_rotation_translation(R, t)


def log(T: Tensor) -> Tensor:
    """Group logarithm ``(V(phi)^{-1} t, phi)`` with ``phi = log(R)``, theta in [0, pi]. [..., 4, 4] -> [..., 6]"""
    phi = so3.log(rotation(T))
    rho = (so3_left_jacobian_inverse(phi) @ translation(T)[..., None])[..., 0]
    return torch.cat([rho, phi], -1)


def compose(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B``, broadcasting. [..., 4, 4] x [..., 4, 4] -> [..., 4, 4]"""
    return A @ B


def inverse(T: Tensor) -> Tensor:
    """``[[R^T, -R^T t], [0, 1]]`` (exact, no matrix inversion). [..., 4, 4] -> [..., 4, 4]"""
    Rt = rotation(T).transpose(-1, -2)
    return from_rotation_translation(Rt, -(Rt @ translation(T)[..., None])[..., 0])


def act(T: Tensor, p: Tensor) -> Tensor:
    """Transform points ``R p + t``. T: [..., 4, 4], p: [..., 3] -> [..., 3]"""
    return (rotation(T) @ p[..., None])[..., 0] + translation(T)


def adjoint(T: Tensor) -> Tensor:
    """Adjoint matrix for the (rho, phi) order: ``[[R, hat(t) R], [0, R]]``. [..., 4, 4] -> [..., 6, 6]"""
    R, t = rotation(T), translation(T)
    top = torch.cat([R, so3.hat(t) @ R], -1)
    bottom = torch.cat([torch.zeros_like(R), R], -1)
    return torch.cat([top, bottom], -2)


def to_features(T: Tensor) -> Tensor:
    """12 numbers per pose: ``[t, R.flatten()]`` (row-major). [..., 4, 4] -> [..., 12]"""
    return torch.cat([translation(T), rotation(T).flatten(-2)], -1)


def from_features(f: Tensor) -> Tensor:
    """Inverse of :func:`to_features` (no re-orthonormalisation). [..., 12] -> [..., 4, 4]"""
    if f.shape[-1] != 12:
        raise GeometryError(f"from_features: last dimension must be 12, got shape {tuple(f.shape)}")
    return from_rotation_translation(f[..., 3:].unflatten(-1, (3, 3)), f[..., :3])
