"""Geometry: SO(3), SE(3), the paper's left-invariant distance (Eqs. 4-5) and the Gaussian on SE(3)."""

from hmdlib.geometry import se3, so3
from hmdlib.geometry.se3_distance import (
    SIGMA_ROTATION,
    SIGMA_TRANSLATION,
    se3_distance_terms,
    se3_group_log_distance,
    se3_left_invariant_distance,
    se3_left_invariant_squared_distance,
)
from hmdlib.geometry.se3_gaussian import (
    SE3ConcentratedGaussian,
    SO3ConcentratedGaussian,
    so3_concentrated_log_normalizer,
    so3_tangent_gaussian_log_normalizer,
)

__all__ = [
    "so3",
    "se3",
    "SIGMA_ROTATION",
    "SIGMA_TRANSLATION",
    "se3_distance_terms",
    "se3_group_log_distance",
    "se3_left_invariant_distance",
    "se3_left_invariant_squared_distance",
    "SE3ConcentratedGaussian",
    "SO3ConcentratedGaussian",
    "so3_concentrated_log_normalizer",
    "so3_tangent_gaussian_log_normalizer",
]
