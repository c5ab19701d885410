"""Interval coverage: how often the samples' central intervals hold the true joint coordinates.

For each example (a frame of a window), joint j and coordinate c (x, y, z of the window's frame), the S
sampled positions ``x_1..x_S`` give a central interval of level ``1 - alpha`` (default 90 %) from their
order statistics ``x_(1) <= ... <= x_(S)``:

    [x_(k), x_(S + 1 - k)],   k = max(1, floor((S + 1) alpha / 2))           (:func:`interval_rank`)

and the coverage is the share of (example, joint, coordinate) entries whose true coordinate ``y`` lies in it
(bounds included), per body part (:mod:`hmdlib.evaluation.body_parts`).

The finite-sample expectation. For a *calibrated* sampler the truth is one more independent draw from the
same law as the samples, so (for a continuous law) the rank of ``y`` among the S + 1 values is uniform on
1..S+1, and ``y`` is in the interval exactly when at least k samples lie below it and at least k above:

    E[coverage] = (S + 1 - 2 k) / (S + 1)                          (:func:`expected_interval_coverage`)

whatever the law. This is at least ``1 - alpha`` once ``(S + 1) alpha / 2 >= 1`` (S >= 19 for 90 %; equal to
it when ``(S + 1) alpha / 2`` is a whole number, e.g. S = 19, 39), and 19/21 = 90.5 % at S = 20. Below that
the rule takes the sample range (k = 1), which holds a fresh draw with probability ``(S - 1) / (S + 1)``
(81.8 % at S = 10). For comparison, ``numpy.quantile(x, [0.05, 0.95])`` (linear interpolation) is not
distribution-free: at S = 20 it holds a fresh Gaussian draw 81.8 % of the time, a uniform one 81.5 %. A
sampler that is too narrow scores below the expectation, one that is too wide above it. The coverage is
per coordinate, so it depends on the axes of the frame (the window's canonical frame here).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from hmdlib.evaluation.body_parts import PARTS_AND_ALL, joint_positions

Tensor = torch.Tensor

__all__ = [
    "IntervalCoverage",
    "interval_rank",
    "expected_interval_coverage",
    "sample_interval",
    "interval_coverage",
]


def _check_level(level: float) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be a number strictly between 0 and 1 (e.g. 0.9), got {level!r}")
    return float(level)


def _check_num_samples(num_samples: int) -> int:
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 2:
        raise ValueError(f"num_samples: an interval needs at least 2 samples, got {num_samples!r}")
    return num_samples


def interval_rank(num_samples: int, level: float = 0.9) -> int:
    """The order-statistic rank k of the interval ``[x_(k), x_(S + 1 - k)]``: ``max(1, floor((S + 1) alpha / 2))``,
    ``alpha = 1 - level``. num_samples: S >= 2."""
    s, level = _check_num_samples(num_samples), _check_level(level)
    # round first: (1 - 0.9) / 2 * 40 is 1.9999999999999996 in floating point, and should be 2
    return max(1, math.floor(round((s + 1) * (1.0 - level) / 2.0, 9)))


def expected_interval_coverage(num_samples: int, level: float = 0.9) -> float:
    """What a calibrated sampler scores: ``(S + 1 - 2 k) / (S + 1)`` with k = :func:`interval_rank` (0.905 at
    S = 20, level 0.9)."""
    k = interval_rank(num_samples, level)
    return (num_samples + 1 - 2 * k) / (num_samples + 1)


def sample_interval(samples: Tensor, level: float = 0.9) -> tuple[Tensor, Tensor]:
    """Per-coordinate central interval ``[x_(k), x_(S + 1 - k)]`` of the samples (:func:`interval_rank`).

    samples: shape=[..., S, J, 4, 4] poses or [..., S, J, 3] positions, S >= 2 on axis -3 (of the positions)
    -> (lower, upper), each shape=[..., J, 3], in the samples' units.
    """
    p = joint_positions(samples, "samples")
    if p.ndim < 3:
        raise ValueError(f"samples must have shape (..., S, J, 3 | 4, 4), got {tuple(samples.shape)}")
    s = p.shape[-3]
    k = interval_rank(s, level)
    lower = torch.kthvalue(p, k, dim=-3).values
    upper = torch.kthvalue(p, s + 1 - k, dim=-3).values
    return lower, upper


@dataclass(frozen=True)
class IntervalCoverage:
    """Which true coordinates the samples' central intervals hold.

    inside: shape=[..., J, 3] bool; lower, upper: shape=[..., J, 3] the intervals (the samples' units);
    level: the nominal level 1 - alpha; num_samples: S; rank: k of ``[x_(k), x_(S + 1 - k)]``.
    """

    inside: Tensor
    lower: Tensor
    upper: Tensor
    level: float
    num_samples: int
    rank: int

    @property
    def expected(self) -> float:
        """The expectation for a calibrated sampler, ``(S + 1 - 2 k) / (S + 1)``."""
        return (self.num_samples + 1 - 2 * self.rank) / (self.num_samples + 1)

    def fraction(self, joints: Sequence[int] | None = None) -> float:
        """Share of the (entry, joint, coordinate) triples held, over ``joints`` (default all)."""
        x = self.inside if joints is None else self.inside[..., list(joints), :]
        return float(x.to(torch.float64).mean())

    def by_body_part(self) -> dict[str, float]:
        """:meth:`fraction` for each part of :data:`~hmdlib.evaluation.body_parts.PARTS_AND_ALL` (22 joints)."""
        self._check_22()
        return {part: self.fraction(joints) for part, joints in PARTS_AND_ALL.items()}

    def width_by_body_part(self) -> dict[str, float]:
        """Mean interval width ``x_(S + 1 - k) - x_(k)`` per part, over entries, joints and coordinates."""
        self._check_22()
        w = (self.upper - self.lower).to(torch.float64)
        return {part: float(w[..., list(joints), :].mean()) for part, joints in PARTS_AND_ALL.items()}

    def _check_22(self) -> None:
        if self.inside.shape[-2] != 22:
            raise ValueError(f"body parts need the 22 SMPL joints, got {self.inside.shape[-2]} joints")


def interval_coverage(samples: Tensor, truth: Tensor, level: float = 0.9) -> IntervalCoverage:
    """The samples' central ``level`` intervals (:func:`sample_interval`) against the true coordinates.

    samples: shape=[..., S, J, 4, 4 | 3], S >= 2; truth: shape=[..., J, 4, 4 | 3] (same ... and J)
    -> :class:`IntervalCoverage` (``.by_body_part()`` for the 22 joints, ``.expected`` for a calibrated
    sampler).
    """
    t = joint_positions(truth, "truth")
    p = joint_positions(samples, "samples")
    if p.ndim < 3 or p.shape[:-3] != t.shape[:-2] or p.shape[-2:] != t.shape[-2:]:
        raise ValueError(
            "samples (..., S, J, .) and truth (..., J, .) must agree in ... and J, got "
            f"{tuple(samples.shape)} and {tuple(truth.shape)}"
        )
    lower, upper = sample_interval(p, level)
    dtype = torch.promote_types(lower.dtype, t.dtype)
    inside = (t.to(dtype) >= lower.to(dtype)) & (t.to(dtype) <= upper.to(dtype))
    s = p.shape[-3]
    return IntervalCoverage(inside, lower, upper, _check_level(level), s, interval_rank(s, level))
