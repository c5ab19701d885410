"""Closed forms against independent oracles (matrix_exp, scipy, roma), accuracy at the edges, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hmdlib.geometry import (
    se3,
    se3_left_invariant_squared_distance,
    so3,
)


def _axes(n: int, gen: torch.Generator) -> torch.Tensor:
    a = torch.randn(n, 3, dtype=torch.float64, generator=gen)
    return a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)


ANGLES = [
    0.0,
    1e-9,
    1e-7,
    1e-5,
    1e-4,
    1.2e-4,
    1e-3,
    0.0186,
    0.02,
    0.1,
    1.0,
    3.0,
    math.pi - 1e-4,
    math.pi - 1e-7,
]


@pytest.mark.parametrize("theta", ANGLES)
def test_closed_form_exp_matches_matrix_exp_float64(theta):
    gen = torch.Generator().manual_seed(1)
    phi = _axes(64, gen) * theta
    xi = torch.cat([torch.randn(64, 3, dtype=torch.float64, generator=gen), phi], -1)
    torch.testing.assert_close(so3.exp(phi), torch.linalg.matrix_exp(so3.hat(phi)), atol=5e-15, rtol=0)
    torch.testing.assert_close(se3.exp(xi), torch.linalg.matrix_exp(se3.hat(xi)), atol=5e-15, rtol=0)
    # and the left Jacobian is the inverse of its inverse
    V = se3.so3_left_jacobian(phi) @ se3.so3_left_jacobian_inverse(phi)
    torch.testing.assert_close(V, torch.eye(3, dtype=torch.float64).expand_as(V), atol=1e-13, rtol=0)


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1.5e-6), (torch.float64, 1e-14)])
@pytest.mark.parametrize("theta", ANGLES + [math.pi])
def test_log_accuracy_across_angles(theta, dtype, tol):
    """Includes the float32 regime near pi (Shepperd/Markley quaternion, no division by sin theta)."""
    gen = torch.Generator().manual_seed(2)
    phi = _axes(256, gen) * theta
    xi = torch.cat([torch.randn(256, 3, dtype=torch.float64, generator=gen), phi], -1)
    R = torch.linalg.matrix_exp(so3.hat(phi))
    out = so3.log(R.to(dtype)).double()
    err = torch.minimum(
        torch.linalg.vector_norm(out - phi, dim=-1), torch.linalg.vector_norm(out + phi, dim=-1)
    )
    if math.pi - theta > 1e-5:  # no sign ambiguity
        err = torch.linalg.vector_norm(out - phi, dim=-1)
    assert err.max() < tol * max(1.0, theta)
    T = torch.linalg.matrix_exp(se3.hat(xi))
    out6 = se3.log(T.to(dtype)).double()
    if math.pi - theta > 1e-5:
        assert (out6 - xi).abs().max() < 4 * tol * max(1.0, theta)
    torch.testing.assert_close(se3.exp(out6), T, atol=4 * tol, rtol=0)


def test_log_against_scipy_and_roma():
    R = Rotation.random(500, random_state=np.random.default_rng(3))
    Rm = torch.as_tensor(R.as_matrix())
    torch.testing.assert_close(so3.log(Rm), torch.as_tensor(R.as_rotvec()), atol=1e-12, rtol=0)
    torch.testing.assert_close(so3.log(Rm), roma.rotmat_to_rotvec(Rm), atol=1e-12, rtol=0)
    phi = torch.as_tensor(R.as_rotvec())
    torch.testing.assert_close(so3.exp(phi), roma.rotvec_to_rotmat(phi), atol=1e-14, rtol=0)
    torch.testing.assert_close(so3.exp(phi), Rm, atol=1e-14, rtol=0)


def test_quaternion_convention_and_euler_against_scipy():
    R = Rotation.random(200, random_state=np.random.default_rng(4))
    q = so3.matrix_to_quaternion(torch.as_tensor(R.as_matrix()))
    q_ref = torch.as_tensor(R.as_quat())  # scipy is scalar-last (x, y, z, w), like roma
    q_ref = torch.where(q_ref[:, 3:] < 0, -q_ref, q_ref)
    torch.testing.assert_close(q, q_ref, atol=1e-12, rtol=0)
    assert torch.all(q[:, 3] >= 0)
    torch.testing.assert_close(
        so3.quaternion_to_matrix(q), torch.as_tensor(R.as_matrix()), atol=1e-12, rtol=0
    )
    angles = np.random.default_rng(5).uniform(-3, 3, (50, 3))
    for conv in ["ZXY", "XYZ", "zyx"]:  # upper case intrinsic in both roma and scipy
        ref = Rotation.from_euler(conv, angles).as_matrix()
        torch.testing.assert_close(
            so3.euler_to_matrix(conv, torch.as_tensor(angles)), torch.as_tensor(ref), atol=1e-12, rtol=0
        )
    R_z = so3.euler_to_matrix("ZXY", torch.tensor([90.0, 0.0, 0.0], dtype=torch.float64), degrees=True)
    torch.testing.assert_close(
        R_z @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64)
    )


def test_uniform_rotations_have_haar_angle_distribution():
    from scipy import stats

    R = so3.uniform((20000,), generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R))
    theta = so3.geodesic_angle(R).numpy()
    # Haar angle CDF (theta - sin theta) / pi; fixed seed, so the p-value is deterministic
    assert stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi).pvalue > 1e-3


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    x=st.lists(st.floats(-10, 10, allow_nan=False), min_size=6, max_size=6),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_gram_schmidt_6d(x, dtype):
    x = torch.tensor(x, dtype=dtype)
    a1, a2 = x[:3], x[3:]
    n1 = torch.linalg.vector_norm(a1)
    cross = torch.linalg.vector_norm(torch.linalg.cross(a1, a2))
    if n1 < 1e-2 or cross < 1e-2 * n1 * max(torch.linalg.vector_norm(a2), 1e-2):
        return  # degenerate input: Gram-Schmidt undefined (parallel or zero columns)
    R = so3.rotation_6d_to_matrix(x).double()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=tol, rtol=0)
    assert abs(torch.linalg.det(R).item() - 1.0) < tol
    # explicit Gram-Schmidt (Zhou et al. 2019)
    a1, a2 = a1.double(), a2.double()
    b1 = a1 / a1.norm()
    b2 = a2 - (b1 @ a2) * b1
    b2 = b2 / b2.norm()
    ref = torch.stack([b1, b2, torch.linalg.cross(b1, b2)], -1)
    torch.testing.assert_close(R, ref, atol=tol * 10, rtol=0)


def test_6d_round_trip_batched():
    R = so3.uniform((3, 1, 2), generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    x = so3.matrix_to_rotation_6d(R)
    assert x.shape == (3, 1, 2, 6)
    torch.testing.assert_close(x[..., :3], R[..., :, 0])
    torch.testing.assert_close(so3.rotation_6d_to_matrix(x), R, atol=1e-14, rtol=0)
    with pytest.raises(ValueError, match="last dimension must be 6"):
        so3.rotation_6d_to_matrix(torch.zeros(2, 5))


def test_project_to_so3_and_features_round_trip():
    gen = torch.Generator().manual_seed(8)
    R = so3.uniform((50,), generator=gen, dtype=torch.float64)
    torch.testing.assert_close(so3.project_to_so3(R), R, atol=1e-12, rtol=0)
    P = so3.project_to_so3(R + 0.05 * torch.randn(50, 3, 3, dtype=torch.float64, generator=gen))
    torch.testing.assert_close(
        P @ P.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(P), atol=1e-12, rtol=0
    )
    assert torch.allclose(torch.linalg.det(P), torch.ones(50, dtype=torch.float64))
    T = se3.from_rotation_translation(R, torch.randn(50, 3, dtype=torch.float64, generator=gen))
    f = se3.to_features(T)
    assert f.shape == (50, 12)
    torch.testing.assert_close(f[:, 3:6], R[:, 0, :])  # row-major: first row of R after t
    torch.testing.assert_close(se3.from_features(f), T, atol=0, rtol=0)
    with pytest.raises(ValueError, match="last dimension must be 12"):
        se3.from_features(torch.zeros(3, 11))
    p = torch.randn(50, 3, dtype=torch.float64, generator=gen)
    torch.testing.assert_close(
        se3.act(T, p), (T @ torch.cat([p, torch.ones(50, 1, dtype=torch.float64)], -1)[..., None])[..., :3, 0]
    )


# ---------------------------------------------------------------- gradients (NaN-at-zero regression tests)

GRAD_ANGLES = {"zero": 0.0, "tiny": 1e-7, "small": 1e-4, "moderate": 0.7, "near_pi": math.pi - 1e-3}


def _rot(theta: float, seed: int = 0) -> torch.Tensor:
    return so3.exp(_axes(2, torch.Generator().manual_seed(seed)) * theta)


@pytest.mark.parametrize("name", list(GRAD_ANGLES))
def test_gradcheck_so3_and_se3(name):
    theta = GRAD_ANGLES[name]
    gen = torch.Generator().manual_seed(9)
    phi = (_axes(2, gen) * theta).requires_grad_()
    xi = torch.cat([torch.randn(2, 3, dtype=torch.float64, generator=gen), phi.detach()], -1).requires_grad_()
    R = _rot(theta).requires_grad_()
    T = se3.exp(xi.detach()).requires_grad_()
    assert torch.autograd.gradcheck(so3.exp, (phi,))
    assert torch.autograd.gradcheck(so3.log, (R,))
    assert torch.autograd.gradcheck(se3.exp, (xi,))
    assert torch.autograd.gradcheck(se3.log, (T,))
    A = se3.exp(torch.randn(2, 6, dtype=torch.float64, generator=gen))
    B = (A @ T.detach()).requires_grad_()
    A = A.requires_grad_()
    # distances between A and B = A exp(xi): relative angle theta
    RA, RB = se3.rotation(A).detach().requires_grad_(), se3.rotation(B).detach().requires_grad_()
    assert torch.autograd.gradcheck(so3.squared_geodesic_angle, (RA, RB))
    assert torch.autograd.gradcheck(se3_left_invariant_squared_distance, (A, B))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("theta", [0.0, 1e-7, math.pi - 1e-6, math.pi])
def test_gradients_finite_at_the_edges(dtype, theta):
    """Regression test: gradients at theta = 0 exactly, and at pi, must not be NaN/inf."""
    R = _rot(theta).to(dtype).requires_grad_()
    so3.log(R).sum().backward()
    assert torch.isfinite(R.grad).all()
    R.grad = None
    so3.squared_geodesic_angle(R).sum().backward()
    assert torch.isfinite(R.grad).all()
    if theta == 0.0:
        assert torch.all(R.grad == 0)  # the minimum of theta^2
    phi = (_axes(2, torch.Generator().manual_seed(0)) * theta).to(dtype).requires_grad_()
    so3.exp(phi).sum().backward()
    assert torch.isfinite(phi.grad).all()
    T = se3.from_rotation_translation(R.detach(), torch.ones(2, 3, dtype=dtype)).requires_grad_()
    se3.log(T).sum().backward()
    assert torch.isfinite(T.grad).all()
    A = T.detach().clone().requires_grad_()
    se3_left_invariant_squared_distance(A, se3.identity((2,), dtype=dtype)).sum().backward()
    assert torch.isfinite(A.grad).all()
