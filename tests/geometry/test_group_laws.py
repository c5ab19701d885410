"""Lie group laws, written once and run on SO(3) and SE(3) (geomstats / jaxlie style).

Each law runs over batch shapes (), (1,), (3, 1, 2), float32 and float64, and four input samplers:
Haar-uniform rotations, exp(randn), near identity exp(1e-7 randn), and angles near pi
(pi - 1e-4 ... pi - 1e-7 and exactly pi). Hypothesis draws the seed, batch shape and dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from hmdlib.geometry import se3, so3

BATCH_SHAPES = [(), (1,), (3, 1, 2)]
DTYPES = [torch.float32, torch.float64]
NEAR_PI_DELTAS = [1e-4, 1e-5, 1e-6, 1e-7, 0.0]
SAMPLERS = ["uniform", "exp_randn", "near_identity", "near_pi"]

# Absolute tolerances on matrix entries / tangent coordinates (translations are O(1)).
TOL = {torch.float32: 2e-5, torch.float64: 1e-11}


@dataclass(frozen=True)
class Group:
    name: str
    module: ModuleType
    tangent_dim: int
    matrix_dim: int


GROUPS = [Group("SO3", so3, 3, 3), Group("SE3", se3, 6, 4)]


def _rotation_part(g: Group, X: torch.Tensor) -> torch.Tensor:
    return X if g.name == "SO3" else se3.rotation(X)


def _phi_part(g: Group, v: torch.Tensor) -> torch.Tensor:
    return v if g.name == "SO3" else v[..., 3:]


def _random_axes(rng: np.random.Generator, batch: tuple[int, ...]) -> np.ndarray:
    a = rng.standard_normal((*batch, 3))
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def sample_tangent(g: Group, sampler: str, batch, rng: np.random.Generator) -> torch.Tensor:
    """float64 tangent vectors whose exp is the sampled element (rotation angle in [0, pi])."""
    v = rng.standard_normal((*batch, g.tangent_dim))
    if sampler == "uniform":
        # Haar rotation from scipy (independent of hmdlib), translation N(0, I)
        phi = Rotation.random(max(math.prod(batch), 1), random_state=rng).as_rotvec().reshape(*batch, 3)
    elif sampler == "exp_randn":
        phi = v[..., -3:]
        theta = np.linalg.norm(phi, axis=-1, keepdims=True)
        phi = np.where(theta > math.pi, phi * (theta - 2 * math.pi) / theta, phi)  # keep |phi| <= pi
    elif sampler == "near_identity":
        phi = 1e-7 * v[..., -3:]
        v = 1e-7 * v
    elif sampler == "near_pi":
        delta = rng.choice(NEAR_PI_DELTAS, size=(*batch, 1))
        phi = _random_axes(rng, batch) * (math.pi - delta)
    else:
        raise AssertionError(sampler)
    v[..., -3:] = phi
    return torch.as_tensor(v, dtype=torch.float64)


def sample_element(g: Group, sampler: str, batch, rng, dtype) -> torch.Tensor:
    """Group elements built by the independent oracle ``matrix_exp(hat(v))`` in float64, then cast."""
    v = sample_tangent(g, sampler, batch, rng)
    return torch.linalg.matrix_exp(g.module.hat(v)).to(dtype)


def _ambiguous_at_pi(g: Group, v: torch.Tensor, dtype) -> torch.Tensor:
    """Where the angle is within rounding of pi, log may return the antipodal axis."""
    theta = torch.linalg.vector_norm(_phi_part(g, v), dim=-1)
    return (math.pi - theta) < 100 * torch.finfo(dtype).eps


law_settings = settings(max_examples=8, deadline=None, derandomize=True)
common = dict(
    seed=st.integers(0, 2**32 - 1), batch=st.sampled_from(BATCH_SHAPES), dtype=st.sampled_from(DTYPES)
)
params = pytest.mark.parametrize("g", GROUPS, ids=lambda g: g.name)
samplers = pytest.mark.parametrize("sampler", SAMPLERS)


@params
@samplers
@law_settings
@given(**common)
def test_exp_of_log_is_identity_map(g, sampler, seed, batch, dtype):
    X = sample_element(g, sampler, batch, np.random.default_rng(seed), dtype)
    out = g.module.exp(g.module.log(X))
    assert out.shape == X.shape and out.dtype == dtype
    torch.testing.assert_close(out, X, atol=TOL[dtype], rtol=0)


@params
@samplers
@law_settings
@given(**common)
def test_log_of_exp_is_identity_map(g, sampler, seed, batch, dtype):
    v = sample_tangent(g, sampler, batch, np.random.default_rng(seed))
    out = g.module.log(g.module.exp(v.to(dtype))).double()
    assert out.shape == v.shape
    err = torch.linalg.vector_norm(out - v, dim=-1)
    # at theta = pi (to rounding) the rotation vector is defined only up to sign: check the
    # angle and that exp maps both back to the same element
    amb = _ambiguous_at_pi(g, v, dtype)
    theta_out = torch.linalg.vector_norm(_phi_part(g, out), dim=-1)
    assert torch.all(theta_out <= math.pi + 4 * torch.finfo(dtype).eps)
    assert torch.all(err[~amb] < 10 * TOL[dtype]), err.max()
    torch.testing.assert_close(
        g.module.exp(out)[amb], g.module.exp(v)[amb], atol=10 * TOL[dtype], rtol=0, check_dtype=False
    )


@params
@law_settings
@given(
    v=hnp.arrays(np.float64, (6,), elements=st.floats(-3.0, 3.0, allow_nan=False)),
    dtype=st.sampled_from(DTYPES),
)
def test_log_of_exp_hypothesis_vectors(g, v, dtype):
    """Shrinkable hypothesis vectors inside the injectivity radius |phi| < pi."""
    v = torch.as_tensor(v[-g.tangent_dim :])
    if torch.linalg.vector_norm(_phi_part(g, v)) > math.pi - 1e-3:
        v = v.clone()
        phi = _phi_part(g, v)
        phi *= (math.pi - 1e-3) / torch.linalg.vector_norm(phi)
    out = g.module.log(g.module.exp(v.to(dtype))).double()
    torch.testing.assert_close(out, v, atol=20 * TOL[dtype], rtol=0)


@params
@samplers
@law_settings
@given(**common)
def test_inverse(g, sampler, seed, batch, dtype):
    X = sample_element(g, sampler, batch, np.random.default_rng(seed), dtype)
    eye = torch.eye(g.matrix_dim, dtype=dtype).expand_as(X)
    torch.testing.assert_close(g.module.compose(X, g.module.inverse(X)), eye, atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(g.module.compose(g.module.inverse(X), X), eye, atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(
        g.module.inverse(X), torch.linalg.inv(X.double()).to(dtype), atol=TOL[dtype], rtol=0
    )
    # log(X^-1) = -log(X) away from pi
    phi = _phi_part(g, g.module.log(X))
    if torch.all(torch.linalg.vector_norm(phi, dim=-1) < 3.0):
        torch.testing.assert_close(
            g.module.log(g.module.inverse(X)), -g.module.log(X), atol=10 * TOL[dtype], rtol=0
        )


@params
@samplers
@law_settings
@given(**common)
def test_associativity_and_identity(g, sampler, seed, batch, dtype):
    rng = np.random.default_rng(seed)
    X, Y, Z = (sample_element(g, sampler, batch, rng, dtype) for _ in range(3))
    m = g.module
    torch.testing.assert_close(
        m.compose(m.compose(X, Y), Z), m.compose(X, m.compose(Y, Z)), atol=TOL[dtype], rtol=0
    )
    e = m.identity(batch, dtype=dtype)
    torch.testing.assert_close(m.compose(e, X), X, atol=0, rtol=0)
    torch.testing.assert_close(m.log(e), torch.zeros(*batch, g.tangent_dim, dtype=dtype), atol=0, rtol=0)
    # closure: the product is still a rigid motion (orthonormal rotation, det +1)
    R = _rotation_part(g, m.compose(X, Y)).double()
    torch.testing.assert_close(
        R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=10 * TOL[dtype], rtol=0
    )
    torch.testing.assert_close(
        torch.linalg.det(R), torch.ones(batch, dtype=torch.float64), atol=10 * TOL[dtype], rtol=0
    )


@params
@samplers
@law_settings
@given(**common)
def test_adjoint_identities(g, sampler, seed, batch, dtype):
    rng = np.random.default_rng(seed)
    m = g.module
    T = sample_element(g, sampler, batch, rng, dtype)
    xi = torch.as_tensor(0.5 * rng.standard_normal((*batch, g.tangent_dim)), dtype=dtype)
    Ad = m.adjoint(T)
    assert Ad.shape == (*batch, g.tangent_dim, g.tangent_dim)
    Ad_xi = (Ad @ xi[..., None])[..., 0]
    # T exp(xi) T^-1 = exp(Ad_T xi)
    torch.testing.assert_close(
        m.compose(m.compose(T, m.exp(xi)), m.inverse(T)), m.exp(Ad_xi), atol=10 * TOL[dtype], rtol=0
    )
    # Ad_T xi = vee(T hat(xi) T^-1)
    torch.testing.assert_close(m.vee(T @ m.hat(xi) @ m.inverse(T)), Ad_xi, atol=10 * TOL[dtype], rtol=0)
    # Ad is a homomorphism: Ad_{TS} = Ad_T Ad_S, Ad_{T^-1} = Ad_T^-1
    S = sample_element(g, "exp_randn", batch, rng, dtype)
    torch.testing.assert_close(m.adjoint(T @ S), Ad @ m.adjoint(S), atol=10 * TOL[dtype], rtol=0)
    torch.testing.assert_close(
        m.adjoint(m.inverse(T)) @ Ad,
        torch.eye(g.tangent_dim, dtype=dtype).expand_as(Ad),
        atol=10 * TOL[dtype],
        rtol=0,
    )


@params
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_hat_vee_round_trip_and_broadcasting(g, batch):
    m = g.module
    v = torch.randn(*batch, g.tangent_dim, dtype=torch.float64)
    assert m.hat(v).shape == (*batch, g.matrix_dim, g.matrix_dim)
    torch.testing.assert_close(m.vee(m.hat(v)), v, atol=0, rtol=0)
    # compose broadcasts leading dimensions
    X = m.exp(torch.randn(3, 1, g.tangent_dim, dtype=torch.float64))
    Y = m.exp(torch.randn(1, 4, g.tangent_dim, dtype=torch.float64))
    assert m.compose(X, Y).shape == (3, 4, g.matrix_dim, g.matrix_dim)
