"""Interval coverage: the calibrated-sampler expectation (S + 1 - 2k) / (S + 1), checked by Monte Carlo on
laws of known width (Gaussian and not), over-confident and under-confident samplers, body parts, bad input.

Tolerances: the (example, joint, coordinate) entries are independent here, so the coverage of M entries has
standard error sqrt(p (1 - p) / M); every Monte Carlo check allows 4 standard errors.
"""

import math

import numpy as np
import pytest
import torch

from hmdlib.evaluation.body_parts import BODY_PARTS, PARTS_AND_ALL
from hmdlib.evaluation.interval_coverage import (
    expected_interval_coverage,
    interval_coverage,
    interval_rank,
    sample_interval,
)
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import HEAD_AND_HANDS, LEGS, UPPER_BODY


def _tolerance(p: float, m: int) -> float:
    return 4.0 * math.sqrt(p * (1.0 - p) / m)


def _gaussian_sampler(n: int, s: int, width: float, seed: int):
    """Truth ~ N(mu, sigma^2) per coordinate, samples ~ N(mu, (width sigma)^2); sigma differs per joint and
    coordinate, mu per example (a calibrated sampler has width 1)."""
    g = torch.Generator().manual_seed(seed)
    sigma = 0.01 + 0.2 * torch.rand(22, 3, generator=g, dtype=torch.float64)
    mu = torch.randn(n, 1, 22, 3, generator=g, dtype=torch.float64)
    samples = mu + width * sigma * torch.randn(n, s, 22, 3, generator=g, dtype=torch.float64)
    truth = mu[:, 0] + sigma * torch.randn(n, 22, 3, generator=g, dtype=torch.float64)
    return samples, truth


def test_the_rank_and_the_calibrated_expectation():
    assert interval_rank(20) == 1 and expected_interval_coverage(20) == pytest.approx(19 / 21)
    assert interval_rank(19) == 1 and expected_interval_coverage(19) == pytest.approx(0.9)
    # (S + 1) alpha / 2 = 2 exactly, which floating point computes as 1.9999999999999996
    assert interval_rank(39) == 2 and expected_interval_coverage(39) == pytest.approx(0.9)
    assert interval_rank(10) == 1 and expected_interval_coverage(10) == pytest.approx(9 / 11)
    assert interval_rank(50) == 2 and expected_interval_coverage(50) == pytest.approx(47 / 51)
    assert expected_interval_coverage(3, level=0.5) == pytest.approx(0.5)
    assert expected_interval_coverage(2) == pytest.approx(1 / 3)  # the range of 2 samples: (S - 1) / (S + 1)
    # at least the level once (S + 1) alpha / 2 >= 1, and never more than 2 / (S + 1) above it
    for level in (0.5, 0.8, 0.9, 0.95):
        for s in range(math.ceil(2 / (1 - level) - 1), 200):
            e = expected_interval_coverage(s, level)
            assert level - 1e-12 <= e < level + 2 / (s + 1) + 1e-12, (level, s)


@pytest.mark.parametrize("s", [10, 20, 39])
def test_a_calibrated_gaussian_sampler_scores_the_expectation(s):
    samples, truth = _gaussian_sampler(n=3000, s=s, width=1.0, seed=s)
    cover = interval_coverage(samples, truth)
    expected = expected_interval_coverage(s)
    assert cover.num_samples == s and cover.rank == interval_rank(s) and cover.expected == expected
    assert cover.fraction() == pytest.approx(expected, abs=_tolerance(expected, 3000 * 22 * 3))
    for part, fraction in cover.by_body_part().items():
        m = 3000 * 3 * len(PARTS_AND_ALL[part])
        assert fraction == pytest.approx(expected, abs=_tolerance(expected, m)), part


def test_the_expectation_does_not_depend_on_the_law():
    """Skewed (exponential) and heavy-tailed (Student t, 2 degrees of freedom) laws score the same."""
    g = torch.Generator().manual_seed(1)
    n, s = 3000, 20
    expo = -torch.log(torch.rand(n, s + 1, 22, 3, generator=g, dtype=torch.float64))
    z = torch.randn(n, s + 1, 22, 3, generator=g, dtype=torch.float64)
    chi2 = (torch.randn(2, n, s + 1, 22, 3, generator=g, dtype=torch.float64) ** 2).sum(0)
    student = z / torch.sqrt(chi2 / 2)
    expected = expected_interval_coverage(s)
    for draws in (expo, student):
        cover = interval_coverage(draws[:, :s], draws[:, s])
        assert cover.fraction() == pytest.approx(expected, abs=_tolerance(expected, n * 66))


def test_over_confident_samplers_score_much_lower_and_too_wide_ones_higher():
    expected = expected_interval_coverage(20)
    narrow = interval_coverage(*_gaussian_sampler(n=2000, s=20, width=0.5, seed=2)).fraction()
    very_narrow = interval_coverage(*_gaussian_sampler(n=2000, s=20, width=0.1, seed=3)).fraction()
    wide = interval_coverage(*_gaussian_sampler(n=2000, s=20, width=2.0, seed=4)).fraction()
    # large-S limit P(|Z| <= w z_0.95): 0.589 for w = 0.5, 0.131 for w = 0.1; at S = 20 the sample range
    # (k = 1, the central 90.5 % on average) is a little wider than the 90 % interval
    assert 0.589 < narrow < expected - 0.2
    assert 0.131 < very_narrow < 0.2
    assert wide > 0.99


def test_numpy_linear_quantiles_at_20_samples_hold_about_82_percent():
    """Issue 14's "about 82 %" is numpy.quantile's default linear rule: ~81.8 % for a Gaussian, not 90.5 %."""
    rng = np.random.default_rng(0)
    m = 201_000  # 67,000 examples of one joint with 3 coordinates
    x, y = rng.standard_normal((m, 20)), rng.standard_normal(m)
    lo, hi = np.quantile(x, [0.05, 0.95], axis=1)
    linear = float(((y >= lo) & (y <= hi)).mean())
    assert linear == pytest.approx(0.818, abs=_tolerance(0.818, m) + 0.001)
    samples = torch.from_numpy(x).reshape(-1, 3, 20).transpose(1, 2)[:, :, None, :]  # (n, S, 1, 3)
    cover = interval_coverage(samples, torch.from_numpy(y).reshape(-1, 1, 3))
    assert cover.fraction() == pytest.approx(19 / 21, abs=_tolerance(19 / 21, m))


def test_the_interval_is_made_of_the_order_statistics_and_the_parts_are_the_skeletons():
    g = torch.Generator().manual_seed(5)
    samples = torch.rand(4, 3, 40, 22, 3, generator=g, dtype=torch.float64)  # (..., S = 40, J, 3)
    lower, upper = sample_interval(samples)
    ordered = samples.sort(dim=-3).values
    assert torch.equal(lower, ordered[..., 1, :, :]) and torch.equal(upper, ordered[..., 38, :, :])  # k = 2
    # truth inside for the legs (0.5 is in [x_(2), x_(39)] of 40 uniform draws but with p ~ 1e-10), far
    # outside elsewhere
    truth = torch.full((4, 3, 22, 3), 5.0, dtype=torch.float64)
    truth[..., list(LEGS), :] = 0.5
    cover = interval_coverage(samples, truth)
    parts = cover.by_body_part()
    assert parts["legs"] == 1.0 and parts["upper_body"] == 0.0 and parts["head_and_hands"] == 0.0
    assert parts["all"] == pytest.approx(len(LEGS) / 22)
    assert BODY_PARTS == {"legs": LEGS, "upper_body": UPPER_BODY, "head_and_hands": HEAD_AND_HANDS}
    widths = cover.width_by_body_part()
    assert widths["all"] == pytest.approx(float((upper - lower).mean()))
    assert 0.8 < widths["legs"] < 1.0  # E[x_(39) - x_(2)] = 37 / 41 for uniform draws


def test_poses_and_positions_give_the_same_coverage():
    g = torch.Generator().manual_seed(6)
    R = so3.exp(torch.randn(5, 7, 22, 3, generator=g, dtype=torch.float64))
    t = torch.randn(5, 7, 22, 3, generator=g, dtype=torch.float64)
    poses = se3.from_rotation_translation(R, t)
    truth = torch.randn(5, 22, 3, generator=g, dtype=torch.float64)
    a = interval_coverage(poses, se3.from_rotation_translation(R[:, 0], truth))
    b = interval_coverage(t, truth)
    assert torch.equal(a.inside, b.inside)
    assert interval_coverage(t.float(), truth).inside.shape == (5, 22, 3)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda s, t: interval_coverage(s[:, :1], t), "at least 2 samples"),
        (lambda s, t: interval_coverage(s, t, level=1.0), "strictly between 0 and 1"),
        (lambda s, t: interval_coverage(s, t, level=0), "strictly between 0 and 1"),
        (lambda s, t: interval_coverage(s, t, level=True), "strictly between 0 and 1"),
        (lambda s, t: interval_coverage(s, t[:, :21]), "must agree"),
        (lambda s, t: interval_coverage(s, t[:2]), "must agree"),
        (lambda s, t: interval_coverage(s[..., :2], t), "samples must have shape"),
        (lambda s, t: interval_coverage(s, t * float("nan")), "truth contains NaN"),
        (lambda s, t: interval_coverage(s.numpy(), t), "samples must be a torch.Tensor"),
        (lambda s, t: interval_coverage(s[:, :, :21], t[:, :21]).by_body_part(), "22 SMPL joints"),
        (lambda s, t: expected_interval_coverage(1), "at least 2 samples"),
    ],
)
def test_bad_input_is_named(call, message):
    samples, truth = torch.randn(3, 5, 22, 3), torch.randn(3, 22, 3)
    with pytest.raises((ValueError, TypeError), match=message):
        call(samples, truth)


def test_the_inference_package_offers_it_beside_the_best_of_s_coverage():
    import hmdlib.inference as inference
    from hmdlib.evaluation import interval_coverage as from_evaluation

    assert inference.interval_coverage is from_evaluation
    assert inference.expected_interval_coverage is expected_interval_coverage
    assert callable(inference.coverage) and inference.diversity.BODY_PARTS is BODY_PARTS
