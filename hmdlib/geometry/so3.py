"""The rotation group SO(3), batched over any leading shape.

Conventions (stated once, see README "Conventions"):

* A rotation is a matrix ``R`` of shape ``(..., 3, 3)`` acting on column vectors: ``p' = R @ p``.
* A tangent vector (axis-angle, rotation vector) is ``phi`` of shape ``(..., 3)``, ``theta = |phi|`` in
  radians, ``R = exp(phi) = expm(hat(phi))``.
* Perturbations are on the right (body frame): ``R (+) phi = R @ exp(phi)``, ``B (-) A = log(A^T B)``.
  This is the side under which the distances of :mod:`hmdlib.geometry.se3_distance` are left-invariant.
* The 6D representation (Zhou et al. 2019) is the first two *columns* of ``R`` concatenated,
  ``(..., 6) = [R[..., :, 0], R[..., :, 1]]``; it maps back by Gram-Schmidt.
* Quaternions, where they appear (via :mod:`roma`), are ``(x, y, z, w)``.

Closed forms use small-angle Taylor branches whose threshold depends on the dtype, with NaN-safe
``torch.where`` (both branches are evaluated on safe inputs, so gradients stay finite), as in jaxlie.
"""

from __future__ import annotations

import torch

from hmdlib.errors import GeometryError

Tensor = torch.Tensor


def _roma():
    # imported on first use: roma imports torch._dynamo, about 2 s that most programs (and notebook kernels) skip
    import roma

    return roma

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "compose",
    "inverse",
    "act",
    "adjoint",
    "identity",
    "uniform",
    "geodesic_angle",
    "squared_geodesic_angle",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "euler_to_matrix",
    "project_to_so3",
    "small_angle_threshold",
]


def small_angle_threshold(dtype: torch.dtype) -> float:
    """theta^2 below which the Taylor branches are used: about sqrt(machine epsilon) of ``dtype``."""
    return float(torch.finfo(dtype).eps) ** 0.5


def hat(phi: Tensor) -> Tensor:
    """Skew-symmetric matrix of ``phi``: ``hat(phi) @ p == cross(phi, p)``.

    phi: shape=[..., 3] -> shape=[..., 3, 3]
    """
    x, y, z = phi.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def vee(omega: Tensor) -> Tensor:
    """Inverse of :func:`hat` (reads the skew part). omega: shape=[..., 3, 3] -> shape=[..., 3]."""
    return torch.stack([omega[..., 2, 1], omega[..., 0, 2], omega[..., 1, 0]], -1)


def identity(batch_shape: tuple[int, ...] = (), dtype=None, device=None) -> Tensor:
    """Identity rotations, shape=[*batch_shape, 3, 3]."""
    return torch.eye(3, dtype=dtype, device=device).expand(*batch_shape, 3, 3).clone()


def uniform(
    batch_shape: tuple[int, ...] = (),
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device=None,
) -> Tensor:
    """Haar-uniform random rotations, from normalised Gaussian quaternions (float64, then cast).

    The angle of a uniform rotation has density ``(1 - cos theta) / pi`` on [0, pi].
    -> shape=[*batch_shape, 3, 3]
    """
    q = torch.randn(*batch_shape, 4, generator=generator, dtype=torch.float64)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return quaternion_to_matrix(q).to(dtype=dtype or torch.get_default_dtype(), device=device)


def _exp_coefficients(theta2: Tensor) -> tuple[Tensor, Tensor]:
    """a = sin(theta)/theta, b = (1 - cos(theta))/theta^2, NaN-safe at theta = 0."""
    small = theta2 < small_angle_threshold(theta2.dtype)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta_safe = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta_safe) / theta_safe)
    # 1 - cos(theta) = 2 sin^2(theta/2): no cancellation for small theta
    half_sin = torch.sin(0.5 * theta_safe)
    b = torch.where(small, 0.5 - theta2 / 24.0, 2.0 * half_sin * half_sin / theta2_safe)
    return a, b


def exp(phi: Tensor) -> Tensor:
    """Rodrigues' formula ``exp(phi) = I + a hat(phi) + b hat(phi)^2``.

    with ``a = sin(theta)/theta``, ``b = (1 - cos theta)/theta^2``. phi: shape=[..., 3] -> shape=[..., 3, 3]
    """
    theta2 = (phi * phi).sum(-1)
    a, b = _exp_coefficients(theta2)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0``, by Shepperd's method (roma). R: [..., 3, 3] -> [..., 4]."""
    q = _roma().rotmat_to_unitquat(R)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrix of a unit quaternion ``(x, y, z, w)``. q: [..., 4] -> [..., 3, 3]."""
    return _roma().unitquat_to_rotmat(q)


def log(R: Tensor) -> Tensor:
    """Rotation vector ``phi`` with ``exp(phi) = R`` and ``|phi| = theta`` in ``[0, pi]``.

    Goes through the quaternion ``(v, w)``, ``w >= 0``: ``theta = 2 atan2(|v|, w)``, ``phi = v theta/|v|``.
    This is accurate near theta = 0 (series ``theta/|v| = 2/w (1 - |v|^2 / (3 w^2))``) and near pi (no
    division by ``sin(theta)``), and its gradient is finite at both ends.

    R: shape=[..., 3, 3] -> shape=[..., 3]
    """
    q = matrix_to_quaternion(R)
    v, w = q[..., :3], q[..., 3]
    n2 = (v * v).sum(-1)
    small = n2 < small_angle_threshold(R.dtype)
    n2_safe = torch.where(small, torch.ones_like(n2), n2)
    n_safe = torch.sqrt(n2_safe)
    w_safe = torch.where(small, w, torch.ones_like(w))  # w ~ 1 on the small branch
    scale = torch.where(
        small,
        2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe)),
        2.0 * torch.atan2(n_safe, w) / n_safe,
    )
    return v * scale[..., None]


def compose(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B``, broadcasting. [..., 3, 3] x [..., 3, 3] -> [..., 3, 3]"""
    return A @ B


def inverse(R: Tensor) -> Tensor:
    """``R^T``. [..., 3, 3] -> [..., 3, 3]"""
    return R.transpose(-1, -2)


def act(R: Tensor, p: Tensor) -> Tensor:
    """Rotate points: ``R @ p``. R: [..., 3, 3], p: [..., 3] -> [..., 3]"""
    return (R @ p[..., None])[..., 0]


def adjoint(R: Tensor) -> Tensor:
    """Adjoint of SO(3): ``R exp(phi) R^T = exp(R phi)``, so ``Ad_R = R``. [..., 3, 3] -> [..., 3, 3]"""
    return R


def _trace_and_skew(A: Tensor, B: Tensor | None) -> tuple[Tensor, Tensor]:
    """``x = tr(A^T B) - 1 = 2 cos(theta)`` and ``y^2 = |vee(M - M^T)|^2 = 4 sin^2(theta)``, M = A^T B.

    Without forming M: ``tr(A^T B) = sum(A * B)`` and ``vee(M - M^T) = -sum_k cross(A[k, :], B[k, :])``
    (the sign is irrelevant under the norm). A, B: [..., 3, 3] (broadcast) -> ([...], [...])
    """
    if B is None:
        x = A.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0
        v = torch.stack(
            [A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]], -1
        )
    else:
        A, B = torch.broadcast_tensors(A, B)
        x = (A * B).sum((-1, -2)) - 1.0
        v = torch.linalg.cross(A, B, dim=-1).sum(-2)
    return x, (v * v).sum(-1)


def geodesic_angle(A: Tensor, B: Tensor | None = None) -> Tensor:
    """Angle in ``[0, pi]`` of ``A^T B`` (of ``A`` when ``B`` is None): the bi-invariant geodesic distance.

    ``theta = atan2(|vee(M - M^T)|, tr(M) - 1)``, accurate over the whole range (no arccos).
    Not differentiable at 0 (it is a norm); use :func:`squared_geodesic_angle` in losses.
    A, B: [..., 3, 3] -> [...]
    """
    x, y2 = _trace_and_skew(A, B)
    return torch.atan2(torch.sqrt(y2), x)


def squared_geodesic_angle(A: Tensor, B: Tensor | None = None) -> Tensor:
    """``theta(A^T B)^2``, smooth away from pi with a finite gradient everywhere (zero at A = B).

    From the trace and the skew part of ``M = A^T B`` (:func:`_trace_and_skew`), ``theta = atan2(y, x)``
    with ``x = 2 cos(theta)``, ``y = 2 sin(theta)``, without the quaternion (about 3x faster than
    ``|log(A^T B)|^2``, its test oracle). Near 0 (``y^2 / x^2`` below :func:`small_angle_threshold`) it
    uses the series ``theta^2 = u^2 (1 - u^2/3 + u^4/5)^2``, ``u^2 = y^2 / x^2``, which is polynomial in
    the entries, so the gradient is exact (zero at A = B). At theta = pi exactly (``y = 0``, ``x < 0``),
    where theta^2 has no derivative, ``y`` is clamped at a tiny value so the gradient stays finite.

    A, B: [..., 3, 3] (broadcast) -> [...]
    """
    x, y2 = _trace_and_skew(A, B)
    tiny = torch.finfo(x.dtype).tiny
    x2 = x * x
    small = (x > 0) & (y2 < small_angle_threshold(x.dtype) * x2)
    # both branches on safe inputs, so that neither produces NaN gradients (jaxlie's double-where)
    u2 = y2 / torch.where(small, x2, torch.ones_like(x2))
    series = u2 * (1.0 - u2 / 3.0 + u2 * u2 / 5.0) ** 2
    theta = torch.atan2(torch.sqrt(torch.where(small, torch.ones_like(y2), y2).clamp_min(tiny)), x)
    return torch.where(small, series, theta * theta)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Alias of :func:`exp`: the axis-angle vector is the rotation vector. [..., 3] -> [..., 3, 3]"""
    return exp(axis_angle)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Alias of :func:`log`. [..., 3, 3] -> [..., 3]"""
    return log(R)


def rotation_6d_to_matrix(x: Tensor) -> Tensor:
    """Zhou et al. (2019) continuous 6D representation -> rotation by Gram-Schmidt.

    ``x = [a1, a2]``: ``b1 = a1/|a1|``, ``b2 = normalise(a2 - (b1.a2) b1)``, ``b3 = b1 x b2``,
    ``R = [b1 b2 b3]`` (columns). Written out (about 2x faster than :func:`roma.special_gramschmidt`,
    its test oracle, whose strided ``vector_norm`` dominates). NaN-safe: a zero column (degenerate input,
    where Gram-Schmidt is undefined) gives a zero column and finite gradients instead of NaN.

    x: shape=[..., 6] -> shape=[..., 3, 3]
    """
    if x.shape[-1] != 6:
        raise GeometryError(f"rotation_6d_to_matrix: last dimension must be 6, got shape {tuple(x.shape)}")
    tiny = torch.finfo(x.dtype).tiny
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 * torch.rsqrt((a1 * a1).sum(-1, keepdim=True).clamp_min(tiny))
    u = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = u * torch.rsqrt((u * u).sum(-1, keepdim=True).clamp_min(tiny))
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2, dim=-1)], -1)


def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    """First two columns of ``R``. [..., 3, 3] -> [..., 6]"""
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)


def euler_to_matrix(convention: str, angles: Tensor, degrees: bool = False) -> Tensor:
    """Rotation from Euler angles with roma's convention strings.

    Upper-case axes (``"ZXY"``) are intrinsic, as in BVH channel order: ``R = R_Z(a0) R_X(a1) R_Y(a2)``.
    angles: [..., len(convention)] -> [..., 3, 3]
    """
    return _roma().euler_to_rotmat(convention, angles, degrees=degrees)


def project_to_so3(M: Tensor) -> Tensor:
    """Closest rotation in Frobenius norm (SVD, det fixed to +1). [..., 3, 3] -> [..., 3, 3]"""
    return _roma().special_procrustes(M)
