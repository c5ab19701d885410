"""The fast closed forms of the training loss against the previous implementations as oracles.

``squared_geodesic_angle`` (trace and skew part) against ``|log(A^T B)|^2`` (the quaternion route),
``rotation_6d_to_matrix`` (written-out Gram-Schmidt) against :func:`roma.special_gramschmidt`: values,
gradients (gradcheck at theta = 0, 1e-7, near pi) and finiteness in float32 and float64.
"""

from __future__ import annotations

import math

import pytest
import roma
import torch

from hmdlib.geometry import so3


def _oracle_squared_angle(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    phi = so3.log(A.transpose(-1, -2) @ B)
    return (phi * phi).sum(-1)


def _pairs(theta: float, n: int, dtype, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    A = so3.uniform((n,), generator=gen, dtype=torch.float64)
    axis = torch.randn(n, 3, dtype=torch.float64, generator=gen)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    return A.to(dtype), (A @ so3.exp(theta * axis)).to(dtype)


EDGE_ANGLES = [0.0, 1e-9, 1e-7, 1e-4, 0.0186, 0.5, 2.0, math.pi - 1e-3, math.pi - 1e-6, math.pi]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_squared_geodesic_angle_matches_quaternion_oracle(theta, dtype):
    A, B = _pairs(theta, 200, dtype)
    got, ref = so3.squared_geodesic_angle(A, B), _oracle_squared_angle(A, B)
    # float32 input rounding limits both to about 1e-6 rad near pi (theta^2 error ~ 2 pi 1e-6)
    atol = 2e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, ref, atol=atol, rtol=1e-5 if dtype == torch.float32 else 1e-10)
    exact = torch.full_like(got, theta * theta)
    torch.testing.assert_close(got, exact, atol=atol, rtol=1e-5 if dtype == torch.float32 else 1e-10)
    # the one-argument form is the angle of A itself
    torch.testing.assert_close(so3.squared_geodesic_angle(A.transpose(-1, -2) @ B), ref, atol=atol, rtol=1e-4)
    torch.testing.assert_close(
        so3.geodesic_angle(A, B), torch.sqrt(ref), atol=1e-3 if dtype == torch.float32 else 1e-7, rtol=0
    )


def test_squared_geodesic_angle_broadcasts():
    A, B = _pairs(0.3, 4, torch.float64)
    got = so3.squared_geodesic_angle(A[:, None], B[None, :])
    assert got.shape == (4, 4)
    torch.testing.assert_close(got, _oracle_squared_angle(A[:, None], B[None, :]))


@pytest.mark.parametrize("theta", [0.0, 1e-7, 1e-3, 1.0, math.pi - 1e-3])
def test_squared_geodesic_angle_gradcheck(theta):
    A, B = _pairs(theta, 3, torch.float64, seed=1)
    A.requires_grad_(), B.requires_grad_()
    assert torch.autograd.gradcheck(so3.squared_geodesic_angle, (A, B))
    # the two formulas extend theta^2 differently off SO(3), so their ambient gradients differ in the
    # normal directions; the tangent parts, skew(R^T G), are the Riemannian gradient and must agree
    ga = torch.autograd.grad(so3.squared_geodesic_angle(A, B).sum(), (A, B))
    gb = torch.autograd.grad(_oracle_squared_angle(A, B).sum(), (A, B))
    for R, x, y in zip((A, B), ga, gb, strict=True):
        tx, ty = R.transpose(-1, -2) @ x, R.transpose(-1, -2) @ y
        torch.testing.assert_close(tx - tx.transpose(-1, -2), ty - ty.transpose(-1, -2), atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("theta", [0.0, 1e-7, math.pi - 1e-6, math.pi])
def test_squared_geodesic_angle_gradient_finite(theta, dtype):
    A, B = _pairs(theta, 8, dtype, seed=2)
    A.requires_grad_(), B.requires_grad_()
    so3.squared_geodesic_angle(A, B).sum().backward()
    assert torch.isfinite(A.grad).all() and torch.isfinite(B.grad).all()
    if theta == 0.0:
        # theta^2 has its minimum at A = B; the float64 inputs are rounded to dtype, so B != A by ~eps
        assert A.grad.abs().max() < (1e-5 if dtype == torch.float32 else 1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gram_schmidt_matches_roma(dtype):
    x = torch.randn(500, 22, 6, generator=torch.Generator().manual_seed(3), dtype=dtype)
    cols = torch.stack([x[..., :3], x[..., 3:]], -1)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    # random 6D codes include nearly parallel columns, which amplify rounding: compare well-posed ones
    a1, a2 = x[..., :3], x[..., 3:]
    ok = torch.linalg.vector_norm(torch.linalg.cross(a1, a2, dim=-1), dim=-1) > 0.1 * (
        torch.linalg.vector_norm(a1, dim=-1) * torch.linalg.vector_norm(a2, dim=-1)
    )
    got, ref = so3.rotation_6d_to_matrix(x), roma.special_gramschmidt(cols)
    torch.testing.assert_close(got[ok], ref[ok], atol=tol, rtol=0)
    xg = x[ok][:50].double().requires_grad_()
    g1 = torch.autograd.grad((so3.rotation_6d_to_matrix(xg) ** 3).sum(), xg)[0]
    c = torch.stack([xg[..., :3], xg[..., 3:]], -1)
    g2 = torch.autograd.grad((roma.special_gramschmidt(c) ** 3).sum(), xg)[0]
    torch.testing.assert_close(g1, g2, atol=1e-10, rtol=1e-8)
    assert torch.autograd.gradcheck(so3.rotation_6d_to_matrix, (xg[:4].detach().requires_grad_(),))


def test_gram_schmidt_degenerate_input_is_finite():
    x = torch.zeros(3, 6, requires_grad=True)
    with torch.no_grad():
        x[1, :3] = torch.tensor([1.0, 0.0, 0.0])  # second column zero
        x[2] = torch.tensor([1.0, 0.0, 0.0, 2.0, 0.0, 0.0])  # parallel columns
    R = so3.rotation_6d_to_matrix(x)
    assert torch.isfinite(R).all()
    R.sum().backward()
    assert torch.isfinite(x.grad).all()
