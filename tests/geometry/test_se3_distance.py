"""The paper's distance, Eqs. (4)-(5): left-invariant, not right-invariant, splits into R^3 x SO(3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hmdlib.geometry import (
    SIGMA_ROTATION,
    SIGMA_TRANSLATION,
    se3,
    se3_distance_terms,
    se3_group_log_distance,
    se3_left_invariant_distance,
    se3_left_invariant_squared_distance,
    so3,
)


def _random_poses(n: int, rng: np.random.Generator, spread: float = 1.0) -> torch.Tensor:
    R = torch.as_tensor(Rotation.random(n, random_state=rng).as_matrix())
    t = torch.as_tensor(spread * rng.standard_normal((n, 3)))
    return se3.from_rotation_translation(R, t)


@settings(max_examples=20, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), s1=st.floats(0.005, 1.0), s2=st.floats(0.01, 2.0))
def test_left_invariance(seed, s1, s2):
    rng = np.random.default_rng(seed)
    A, B, g = (_random_poses(16, rng) for _ in range(3))
    d = se3_left_invariant_squared_distance(A, B, s1, s2)
    torch.testing.assert_close(
        se3_left_invariant_squared_distance(g @ A, g @ B, s1, s2), d, rtol=1e-9, atol=1e-9
    )
    # the group-log distance is left-invariant too
    dl = se3_group_log_distance(A, B, s1, s2)
    torch.testing.assert_close(se3_group_log_distance(g @ A, g @ B, s1, s2), dl, rtol=1e-7, atol=1e-7)


def test_not_right_invariant_counterexample():
    """A = I, B = rotation by 90 deg about Y, g = translation by 1 m along X.

    d(A, B)^2 = (pi/2)^2 / s2^2, while Ag and Bg are 1 m apart in X and Z: ||t_Ag - t_Bg||^2 = 2 m^2.
    """
    A = se3.identity(dtype=torch.float64)
    B = se3.from_rotation_translation(
        so3.exp(torch.tensor([0.0, math.pi / 2, 0.0], dtype=torch.float64)),
        torch.zeros(3, dtype=torch.float64),
    )
    g = se3.from_rotation_translation(
        torch.eye(3, dtype=torch.float64), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    )
    d_AB = se3_left_invariant_squared_distance(A, B)
    d_AgBg = se3_left_invariant_squared_distance(A @ g, B @ g)
    torch.testing.assert_close(
        d_AB, torch.tensor((math.pi / 2) ** 2 / SIGMA_ROTATION**2, dtype=torch.float64)
    )
    torch.testing.assert_close(d_AgBg - d_AB, torch.tensor(2.0 / SIGMA_TRANSLATION**2, dtype=torch.float64))
    torch.testing.assert_close(se3_left_invariant_squared_distance(g @ A, g @ B), d_AB)  # left: unchanged


def _curve_length(path: torch.Tensor, s1: float, s2: float) -> float:
    """Length of a discretised curve [N, 4, 4] under the left-invariant metric diag(s1^2 I, s2^2 I).

    Body velocity A^-1 dA/ds by central differences; speed^2 = |v|^2 / s1^2 + |omega|^2 / s2^2.
    """
    ds = 1.0 / (path.shape[0] - 1)
    dA = (path[2:] - path[:-2]) / (2 * ds)
    body = se3.inverse(path[1:-1]) @ dA
    v, omega = body[:, :3, 3], so3.vee(body[:, :3, :3])
    speed = torch.sqrt((v * v).sum(-1) / s1**2 + (omega * omega).sum(-1) / s2**2)
    return float(speed.mean())  # the curves below have constant speed


def test_split_form_is_the_riemannian_product_distance():
    """Eq. (4) equals the metric length of the product geodesic (t linear, R along its SO(3) geodesic),
    and the one-parameter subgroup A exp(s xi) is longer: its length is the group-log distance."""
    rng = np.random.default_rng(10)
    s1, s2 = 0.3, 0.5
    A, B = _random_poses(1, rng)[0], _random_poses(1, rng)[0]
    s = torch.linspace(0, 1, 2001, dtype=torch.float64)
    phi = so3.log(se3.rotation(A).T @ se3.rotation(B))
    R_path = se3.rotation(A) @ so3.exp(s[:, None] * phi)
    t_path = se3.translation(A) + s[:, None] * (se3.translation(B) - se3.translation(A))
    product_geodesic = se3.from_rotation_translation(R_path, t_path)
    length = _curve_length(product_geodesic, s1, s2)
    assert length == pytest.approx(float(se3_left_invariant_distance(A, B, s1, s2)), rel=1e-6)
    xi = se3.log(se3.inverse(A) @ B)
    subgroup = A @ se3.exp(s[:, None] * xi)
    torch.testing.assert_close(subgroup[-1], B)
    length_subgroup = _curve_length(subgroup, s1, s2)
    assert length_subgroup == pytest.approx(float(se3_group_log_distance(A, B, s1, s2)), rel=1e-6)
    assert length_subgroup > 1.01 * length


def test_group_log_distance_differs_except_for_pure_translation():
    rng = np.random.default_rng(11)
    A, B = _random_poses(200, rng), _random_poses(200, rng)
    split = se3_left_invariant_distance(A, B)
    group_log = se3_group_log_distance(A, B)
    assert torch.all(group_log >= split * (1 - 1e-12))  # the product geodesic is the shortest
    assert torch.median(group_log / split) > 1.05
    B_t = se3.from_rotation_translation(se3.rotation(A), se3.translation(B))
    torch.testing.assert_close(se3_group_log_distance(A, B_t), se3_left_invariant_distance(A, B_t))


def test_terms_broadcast_and_weights():
    rng = np.random.default_rng(12)
    A = _random_poses(6, rng).reshape(3, 1, 2, 4, 4)
    B = _random_poses(2, rng)
    t2, th2 = se3_distance_terms(A, B)
    assert t2.shape == th2.shape == (3, 1, 2)
    ref_t2 = ((se3.translation(A) - se3.translation(B)) ** 2).sum(-1)
    ref_th = torch.as_tensor(
        Rotation.from_matrix(
            (se3.rotation(A).transpose(-1, -2) @ se3.rotation(B)).reshape(-1, 3, 3).numpy()
        ).magnitude()
    ).reshape(3, 1, 2)
    torch.testing.assert_close(t2, ref_t2)
    torch.testing.assert_close(th2, ref_th**2)
    d2 = se3_left_invariant_squared_distance(A, B, 0.5, 0.25)
    torch.testing.assert_close(d2, ref_t2 / 0.25 + ref_th**2 / 0.0625)
    torch.testing.assert_close(se3_left_invariant_distance(A, B, 0.5, 0.25), torch.sqrt(d2))
    assert torch.all(se3_left_invariant_squared_distance(A, A) < 1e-20)
