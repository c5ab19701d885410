"""Diversity, fit and two-sample statistics for sets of sampled poses (amortised q(z|x) vs MCMC).

Poses are ``(..., S, J, 4, 4)`` global SE(3) poses or ``(..., S, J, 3)`` joint positions (metres), with S
samples per observation and any leading batch dimensions. All functions are batched torch code.

* Per-joint spread: ``spread_j = 1/S sum_s || p_sj - pbar_j ||``, ``pbar_j = 1/S sum_s p_sj``.
* Average pairwise distance (APD; Yuan & Kitani 2020, DLow, Eq. 10 of its paper) over the flattened joint
  positions ``y_s in R^{3J}``: ``APD = 1 / (S (S - 1)) sum_{s != s'} || y_s - y_s' ||``.
* Energy distance (Szekely & Rizzo 2013), U-statistic form, for samples X (n) and Y (m):
  ``E = 2/(n m) sum_ij |x_i - y_j| - 1/(n(n-1)) sum_{i != i'} |x_i - x_i'| - 1/(m(m-1)) sum_{j != j'} |y_j - y_j'|``,
  an unbiased estimate of ``2 E|X - Y| - E|X - X'| - E|Y - Y'|``, which is zero iff the laws are equal.
* MMD (Gretton et al. 2012, Eq. 3), unbiased estimate of the squared MMD with the Gaussian kernel
  ``k(a, b) = exp(-|a - b|^2 / (2 h^2))`` and the median heuristic ``h = median_{i<j} |w_i - w_j|`` over the
  pooled sample ``w``:
  ``MMD_u^2 = 1/(n(n-1)) sum_{i != i'} k(x_i, x_i') + 1/(m(m-1)) sum_{j != j'} k(y_j, y_j') - 2/(n m) sum_ij k(x_i, y_j)``
  (can be slightly negative when the laws are equal).
* :func:`spread_and_error`: is a sampler diverse *where the pose is ambiguous*? Per body part, the spread
  of the samples beside the error of their mean (for a calibrated sampler, whose truth is one more draw,
  ``spread / error = sqrt((S - 1) / (S + 1))``, 0.90 at S = 10), and
  the rank correlation over examples between spread and error (> 0: more spread where the error is larger).
* :func:`permutation_test`: p-value of either statistic under the null of equal laws, by re-splitting the
  pooled sample at random: ``p = (1 + #{T_perm >= T_obs}) / (1 + P)``.
* Two kinds of coverage. :func:`coverage` is a best-of-S score: the smallest per-sample MPJPE and the share
  of samples within a distance threshold of the truth (does *some* sample come close?).
  :func:`interval_coverage` (from :mod:`hmdlib.evaluation.interval_coverage`, re-exported here) is the
  calibration check: how often the samples' central 90 % per-coordinate intervals
  ``[x_(k), x_(S + 1 - k)]`` hold the true coordinates, which for a calibrated sampler is
  :func:`expected_interval_coverage` ``= (S + 1 - 2k) / (S + 1)`` (19/21 = 90.5 % at S = 20).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from hmdlib.evaluation.body_parts import BODY_PARTS
from hmdlib.evaluation.interval_coverage import (
    IntervalCoverage,
    expected_interval_coverage,
    interval_coverage,
    sample_interval,
)
from hmdlib.geometry import se3, so3
from hmdlib.inference.errors import InferenceInputError
from hmdlib.skeleton import HEAD_AND_HANDS, LEGS, UPPER_BODY

Tensor = torch.Tensor

__all__ = [
    "joint_positions",
    "pose_features",
    "per_joint_spread",
    "spread_by_body_part",
    "average_pairwise_distance",
    "energy_distance",
    "mmd",
    "median_heuristic_bandwidth",
    "permutation_test",
    "TwoSampleTest",
    "head_hands_fit",
    "coverage",
    "Coverage",
    "interval_coverage",
    "IntervalCoverage",
    "expected_interval_coverage",
    "sample_interval",
    "spread_and_error",
    "BODY_PARTS",
]

# BODY_PARTS (hmdlib.evaluation.body_parts): the joint groups spread_and_error and interval_coverage report,
# the legs (least determined by a headset), the upper body, and the three observed joints (which a good
# sampler keeps where they were observed).


def joint_positions(poses: Tensor) -> Tensor:
    """(..., J, 4, 4) poses -> (..., J, 3) translations; (..., J, 3) positions pass through."""
    if poses.shape[-2:] == (4, 4):
        return se3.translation(poses)
    if poses.ndim >= 2 and poses.shape[-1] == 3:
        return poses
    raise InferenceInputError(
        f"poses must have shape (..., J, 4, 4) or (..., J, 3), got {tuple(poses.shape)}"
    )


def pose_features(poses: Tensor, joints: Sequence[int] | None = None) -> Tensor:
    """Flattened joint positions ``y in R^{3J}``: (..., J, 4, 4) or (..., J, 3) -> (..., 3 J') for J' joints."""
    p = joint_positions(poses)
    if joints is not None:
        p = p[..., list(joints), :]
    return p.flatten(-2)


def per_joint_spread(samples: Tensor) -> Tensor:
    """Mean distance of each joint to its sample mean. samples: (..., S, J, 4, 4 | 3) -> (..., J) metres."""
    p = joint_positions(samples)
    if p.ndim < 3:
        raise InferenceInputError(f"samples must have shape (..., S, J, ...), got {tuple(samples.shape)}")
    return torch.linalg.vector_norm(p - p.mean(-3, keepdim=True), dim=-1).mean(-2)


def spread_by_body_part(samples: Tensor) -> dict[str, Tensor]:
    """:func:`per_joint_spread` averaged over the legs, the upper body and all joints: each (...)."""
    spread = per_joint_spread(samples)
    if spread.shape[-1] != 22:
        raise InferenceInputError(f"samples must have the 22 SMPL joints, got {spread.shape[-1]}")
    return {
        "legs": spread[..., list(LEGS)].mean(-1),
        "upper_body": spread[..., list(UPPER_BODY)].mean(-1),
        "all": spread.mean(-1),
    }


def _pairwise(a: Tensor, b: Tensor) -> Tensor:
    # the matmul shortcut of cdist loses ~1e-4 m to cancellation in float32
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def average_pairwise_distance(samples: Tensor, joints: Sequence[int] | None = None) -> Tensor:
    """APD of DLow over the flattened joint positions. samples: (..., S, J, 4, 4 | 3), S >= 2 -> (...) metres."""
    y = pose_features(samples, joints)
    s = y.shape[-2]
    if s < 2:
        raise InferenceInputError(f"samples: APD needs at least 2 samples, got {s}")
    return _pairwise(y, y).sum((-2, -1)) / (s * (s - 1))


def _check_two_samples(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    if x.ndim < 2 or y.ndim < 2 or x.shape[-1] != y.shape[-1] or x.shape[:-2] != y.shape[:-2]:
        raise InferenceInputError(
            f"x and y must have shapes (..., n, D) and (..., m, D) with the same ... and D, got {tuple(x.shape)}, {tuple(y.shape)}"
        )
    if x.shape[-2] < 2 or y.shape[-2] < 2:
        raise InferenceInputError("x and y need at least 2 samples each")
    dtype = torch.promote_types(torch.promote_types(x.dtype, y.dtype), torch.float64)
    return x.to(dtype), y.to(dtype)


def _pairwise_median(d: Tensor) -> Tensor:
    """Median of the strictly upper-triangular entries of (..., N, N), midpoint for an even count."""
    iu = torch.triu_indices(d.shape[-1], d.shape[-1], offset=1, device=d.device)
    v = d[..., iu[0], iu[1]]
    k = v.shape[-1]  # torch.median returns the lower of the two middle values
    return 0.5 * (torch.kthvalue(v, (k + 1) // 2, -1).values + torch.kthvalue(v, k // 2 + 1, -1).values)


def median_heuristic_bandwidth(x: Tensor, y: Tensor) -> Tensor:
    """``h = median_{i<j} |w_i - w_j|`` over the pooled sample w = (x, y). (..., n, D), (..., m, D) -> (...)"""
    x, y = _check_two_samples(x, y)
    w = torch.cat([x, y], -2)
    return _pairwise_median(_pairwise(w, w))


def _split_sums(matrix: Tensor, member: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sums of a zero-diagonal pooled matrix over the x-x, y-y and x-y blocks of each split.

    matrix: (..., N, N); member: (P, N) with 1 for x, 0 for y -> three (..., P) tensors.
    """
    a = member.to(matrix.dtype)
    b = 1.0 - a
    ma = a @ matrix  # (..., P, N): row sums restricted to x
    mb = b @ matrix
    return (ma * a).sum(-1), (mb * b).sum(-1), (ma * b).sum(-1)


def _statistic_from_pooled(matrix: Tensor, member: Tensor, n: int, m: int, kind: str) -> Tensor:
    sxx, syy, sxy = _split_sums(matrix, member)
    if kind == "energy":
        return 2.0 * sxy / (n * m) - sxx / (n * (n - 1)) - syy / (m * (m - 1))
    return sxx / (n * (n - 1)) + syy / (m * (m - 1)) - 2.0 * sxy / (n * m)


def _pooled_matrix(x: Tensor, y: Tensor, kind: str, bandwidth) -> Tensor:
    w = torch.cat([x, y], -2)
    d = _pairwise(w, w)
    if kind == "energy":
        out = d
    elif kind == "mmd":
        if bandwidth is None:
            h = _pairwise_median(d)
        else:
            h = torch.as_tensor(bandwidth, dtype=d.dtype, device=d.device)
        if torch.any(h <= 0):
            raise InferenceInputError("mmd: the bandwidth is zero (all samples identical?); pass bandwidth=")
        out = torch.exp(-(d * d) / (2.0 * h[..., None, None] ** 2))
    else:
        raise InferenceInputError(f"statistic must be 'energy' or 'mmd', got {kind!r}")
    eye = torch.eye(w.shape[-2], dtype=torch.bool, device=w.device)
    return out.masked_fill(eye, 0.0)  # the U-statistics leave out i = i'


def _observed_member(n: int, m: int, device) -> Tensor:
    return torch.cat([torch.ones(n, device=device), torch.zeros(m, device=device)])[None]


def energy_distance(x: Tensor, y: Tensor) -> Tensor:
    """Unbiased (U-statistic) energy distance. x: (..., n, D), y: (..., m, D) -> (...) float64, ~0 iff same law."""
    x, y = _check_two_samples(x, y)
    n, m = x.shape[-2], y.shape[-2]
    return _statistic_from_pooled(
        _pooled_matrix(x, y, "energy", None), _observed_member(n, m, x.device), n, m, "energy"
    )[..., 0]


def mmd(x: Tensor, y: Tensor, bandwidth: float | Tensor | None = None) -> Tensor:
    """Unbiased squared MMD, Gaussian kernel; bandwidth h (default: median heuristic on the pooled sample).

    x: (..., n, D), y: (..., m, D); bandwidth: float or (...) -> (...) float64.
    """
    x, y = _check_two_samples(x, y)
    n, m = x.shape[-2], y.shape[-2]
    return _statistic_from_pooled(
        _pooled_matrix(x, y, "mmd", bandwidth), _observed_member(n, m, x.device), n, m, "mmd"
    )[..., 0]


@dataclass(frozen=True)
class TwoSampleTest:
    """statistic: (...) observed value; p_value: (...); null: (..., P) the statistic on random re-splits."""

    statistic: Tensor
    p_value: Tensor
    null: Tensor


def permutation_test(
    x: Tensor,
    y: Tensor,
    statistic: str = "energy",
    num_permutations: int = 500,
    generator: torch.Generator | None = None,
    bandwidth: float | Tensor | None = None,
    chunk_size: int = 256,
) -> TwoSampleTest:
    """Permutation test of equal laws with the energy distance or the MMD (fixed pooled bandwidth).

    x: (..., n, D), y: (..., m, D); the same P re-splits serve every batch element. The pooled distance
    (kernel) matrix is computed once; each re-split costs two (P, N) x (N, N) products.
    """
    x, y = _check_two_samples(x, y)
    if num_permutations < 1:
        raise InferenceInputError(f"num_permutations must be >= 1, got {num_permutations}")
    n, m = x.shape[-2], y.shape[-2]
    matrix = _pooled_matrix(x, y, statistic, bandwidth)
    observed = _statistic_from_pooled(matrix, _observed_member(n, m, x.device), n, m, statistic)[..., 0]
    nulls = []
    for start in range(0, num_permutations, chunk_size):
        p = min(chunk_size, num_permutations - start)
        keys = torch.rand(p, n + m, generator=generator, dtype=torch.float64).to(x.device)
        member = (keys.argsort(-1).argsort(-1) < n).to(matrix.dtype)
        nulls.append(_statistic_from_pooled(matrix, member, n, m, statistic))
    null = torch.cat(nulls, -1)
    p_value = (1.0 + (null >= observed[..., None]).sum(-1)) / (1.0 + num_permutations)
    return TwoSampleTest(observed, p_value, null)


def head_hands_fit(
    samples: Tensor, observed: Tensor, joints: Sequence[int] = HEAD_AND_HANDS
) -> dict[str, Tensor]:
    """Errors of sampled poses at the observed joints.

    samples: (..., S, 22, 4, 4); observed: (..., len(joints), 4, 4) -> {"position_error": (..., S, len(joints))
    metres, "angle_error": (..., S, len(joints)) radians (geodesic angle of R_sample^T R_observed)}.
    """
    joints = list(joints)
    if samples.shape[-2:] != (4, 4) or samples.ndim < 4:
        raise InferenceInputError(f"samples must have shape (..., S, 22, 4, 4), got {tuple(samples.shape)}")
    if observed.shape[-3:] != (len(joints), 4, 4):
        raise InferenceInputError(
            f"observed must have shape (..., {len(joints)}, 4, 4), got {tuple(observed.shape)}"
        )
    pred = samples[..., joints, :, :]
    obs = observed.to(pred.dtype).unsqueeze(-4)
    return {
        "position_error": torch.linalg.vector_norm(se3.translation(pred) - se3.translation(obs), dim=-1),
        "angle_error": so3.geodesic_angle(se3.rotation(pred), se3.rotation(obs)),
    }


@dataclass(frozen=True)
class Coverage:
    """errors: (..., S) mean per-joint position error of each sample to the truth (m); min_error: (...);
    best_index: (...) the sample achieving it; fraction_within: (...) share of samples with error <= threshold."""

    errors: Tensor
    min_error: Tensor
    best_index: Tensor
    fraction_within: Tensor


def coverage(
    samples: Tensor, truth: Tensor, threshold: float = 0.05, joints: Sequence[int] | None = None
) -> Coverage:
    """How close the best samples come to the true pose: min-over-samples MPJPE and the share within ``threshold``.

    A best-of-S score, not a calibration check: a set that is far too wide still has a close sample. For
    how often the samples' intervals hold the truth, see :func:`interval_coverage`.
    samples: (..., S, J, 4, 4 | 3); truth: (..., J, 4, 4 | 3); joints: subset (e.g. ``LEGS``), default all.
    """
    p, t = joint_positions(samples), joint_positions(truth)
    if p.shape[:-3] != t.shape[:-2] or p.shape[-2:] != t.shape[-2:]:
        raise InferenceInputError(
            f"samples (..., S, J, .) and truth (..., J, .) disagree: {tuple(samples.shape)}, {tuple(truth.shape)}"
        )
    if joints is not None:
        p, t = p[..., list(joints), :], t[..., list(joints), :]
    errors = torch.linalg.vector_norm(p - t.unsqueeze(-3), dim=-1).mean(-1)
    best = errors.min(-1)
    return Coverage(errors, best.values, best.indices, (errors <= threshold).to(errors.dtype).mean(-1))


def spread_and_error(
    samples: Tensor, truth: Tensor, center: Tensor | None = None
) -> dict[str, dict[str, float]]:
    """Spread of samples against the error of their centre, per body part of :data:`BODY_PARTS` and ``"all"``.

    samples: (N, S, 22, 4, 4 | 3), S >= 2 samples for each of N examples; truth: (N, 22, 4, 4 | 3);
    center: (N, 22, ...) the point estimate whose error is compared (default: the sample mean; pass the
    decoded posterior mean to score that). Returns, per part, in metres: ``spread`` (mean of
    :func:`per_joint_spread`), ``error`` (mean distance of the truth to the centre), ``ratio`` =
    spread / error (<< 1: over-confident; a calibrated sampler, scored against its own sample mean, gives
    ``sqrt((S - 1) / (S + 1))``, 0.90 at S = 10, since both distances then have Gaussian scales
    ``sigma sqrt(1 -+ 1/S)``), and ``rank_correlation`` (Spearman, over
    the N examples, of the part's mean spread and mean error; NaN when either is constant).
    """
    from scipy.stats import spearmanr

    p, t = joint_positions(samples), joint_positions(truth)
    if p.ndim != 4 or p.shape[1] < 2 or t.shape != (p.shape[0], *p.shape[2:]) or p.shape[-2] != 22:
        raise InferenceInputError(
            f"samples must be (N, S >= 2, 22, .) and truth (N, 22, .), got {tuple(samples.shape)}, {tuple(truth.shape)}"
        )
    mean = p.mean(1)
    c = mean if center is None else joint_positions(center)
    if c.shape != t.shape:
        raise InferenceInputError(
            f"center must have the shape of truth {tuple(t.shape)}, got {tuple(c.shape)}"
        )
    spread = torch.linalg.vector_norm(p - mean[:, None], dim=-1).mean(1)  # (N, 22)
    error = torch.linalg.vector_norm(t - c, dim=-1)  # (N, 22)
    out: dict[str, dict[str, float]] = {}
    for part, joints in {**BODY_PARTS, "all": tuple(range(22))}.items():
        sp, er = spread[:, list(joints)].mean(-1).double(), error[:, list(joints)].mean(-1).double()
        constant = bool((sp == sp[0]).all() or (er == er[0]).all())
        rho = float("nan") if constant else float(spearmanr(sp.cpu().numpy(), er.cpu().numpy())[0])
        out[part] = {
            "spread": float(sp.mean()),
            "error": float(er.mean()),
            "ratio": float(sp.mean() / er.mean()),
            "rank_correlation": rho,
        }
    return out
