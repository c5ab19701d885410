"""Known-answer audit of the evaluation metrics against independent numpy computations (explicit per-frame
loops of the formulas of docs/evaluation.md), and the errors for empty, NaN and mismatched inputs."""

import math

import numpy as np
import pytest
import torch

from hmdlib.evaluation import (
    BODY_PARTS,
    evaluate_poses,
    expected_interval_coverage,
    interval_coverage,
    per_joint_errors,
    smoothness,
)

FPS = 30.0
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
LEGS = [1, 2, 4, 5, 7, 8, 10, 11]  # hips, knees, ankles, feet (README joint order)
UPPER = [3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21]  # spine, neck, collars, head, arms
ALL = list(range(22))


def _rotations(rng, shape):
    q = rng.normal(size=(*shape, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _se3(R, p):
    X = np.zeros((*R.shape[:-2], 4, 4))
    X[..., :3, :3], X[..., :3, 3], X[..., 3, 3] = R, p, 1.0
    return X


def _angle(A, B):
    M = np.swapaxes(A, -1, -2) @ B
    return np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1))


def _local(R):
    out = R.copy()
    for j in range(1, 22):
        out[..., j, :, :] = np.swapaxes(R[..., PARENTS[j], :, :], -1, -2) @ R[..., j, :, :]
    return out


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    N, T = 2, 10
    Rp, Rt = _rotations(rng, (N, T, 22)), _rotations(rng, (N, T, 22))
    pp, pt = rng.normal(size=(N, T, 22, 3)), rng.normal(size=(N, T, 22, 3))
    return Rp, Rt, pp, pt, torch.tensor(_se3(Rp, pp)), torch.tensor(_se3(Rt, pt))


def _diff(p, t, order):
    coeffs = {0: [1], 1: [1, -1], 2: [1, -2, 1], 3: [1, -3, 3, -1]}[order]
    return sum(c * p[:, t - i] for i, c in enumerate(coeffs)) * FPS**order


def _mean_norm(f, first, start, T, joints):
    """Mean over windows, frames t >= max(first, start) and joints of |f(t)|, frame by frame."""
    return float(np.mean([np.linalg.norm(f(t)[:, joints], axis=-1) for t in range(max(first, start), T)]))


@pytest.mark.parametrize("start_frame", [0, 2, 5])
def test_evaluate_poses_matches_the_formulas_frame_by_frame(case, start_frame):
    Rp, Rt, pp, pt, P, Q = case
    T, sf = pp.shape[1], start_frame
    m = evaluate_poses(P, Q, fps=FPS, start_frame=sf)
    ref = {}
    for prefix, js in (("", ALL), ("legs_", LEGS)):
        ref[f"{prefix}position_error_cm"] = 100 * _mean_norm(lambda t: pp[:, t] - pt[:, t], 0, sf, T, js)
        vel_err = lambda t: _diff(pp, t, 1) - _diff(pt, t, 1)  # noqa: E731
        ref[f"{prefix}velocity_error_cm_s"] = 100 * _mean_norm(vel_err, 1, sf, T, js)
        ref[f"{prefix}acceleration_cm_s2"] = 100 * _mean_norm(lambda t: _diff(pp, t, 2), 2, sf, T, js)
        ref[f"{prefix}gt_acceleration_cm_s2"] = 100 * _mean_norm(lambda t: _diff(pt, t, 2), 2, sf, T, js)
    ref["mpjpe_cm"], ref["mpjve_cm_s"] = ref["position_error_cm"], ref["velocity_error_cm_s"]
    ref["jitter_km_s3"] = _mean_norm(lambda t: _diff(pp, t, 3), 3, sf, T, ALL) / 1000
    ref["gt_jitter_km_s3"] = _mean_norm(lambda t: _diff(pt, t, 3), 3, sf, T, ALL) / 1000
    for key, js in (("upper_pe_cm", UPPER), ("lower_pe_cm", [0, *LEGS]), ("root_pe_cm", [0]),
                    ("head_pe_cm", [15]), ("hand_pe_cm", [20, 21])):  # fmt: skip
        ref[key] = 100 * _mean_norm(lambda t: pp[:, t] - pt[:, t], 0, sf, T, js)
    Lp, Lt = _local(Rp)[:, sf:], _local(Rt)[:, sf:]
    ref["mpjre_deg"] = math.degrees(_angle(Lp, Lt)[..., 1:].mean())
    ref["mpjgre_deg"] = math.degrees(_angle(Rp[:, sf:], Rt[:, sf:]).mean())
    for key, js in (("root_rotation_error_deg", [0]), ("head_rotation_error_deg", [15]),
                    ("hand_rotation_error_deg", [20, 21])):  # fmt: skip
        ref[key] = math.degrees(_angle(Rp[:, sf:, js], Rt[:, sf:, js]).mean())
    ref["num_frames"], ref["num_windows"] = T - sf, 2
    for key, value in ref.items():
        assert m[key] == pytest.approx(value, rel=1e-9, abs=1e-9), key


@pytest.mark.parametrize("start_frame", [0, 4])
def test_per_joint_errors_and_smoothness_match_the_formulas(case, start_frame):
    Rp, Rt, pp, pt, P, Q = case
    T, sf = pp.shape[1], start_frame

    def per_joint(f, first):
        return np.mean([np.linalg.norm(f(t), axis=-1) for t in range(max(first, sf), T)], axis=(0, 1))

    pj = per_joint_errors(P, Q, FPS, sf)
    np.testing.assert_allclose(
        pj["position_cm"], 100 * per_joint(lambda t: pp[:, t] - pt[:, t], 0), rtol=1e-9
    )
    vel = per_joint(lambda t: _diff(pp, t, 1) - _diff(pt, t, 1), 1)
    np.testing.assert_allclose(pj["velocity_cm_s"], 100 * vel, rtol=1e-9)
    np.testing.assert_allclose(
        pj["acceleration_cm_s2"], 100 * per_joint(lambda t: _diff(pp, t, 2), 2), rtol=1e-9
    )
    rot = np.degrees(_angle(_local(Rp)[:, sf:], _local(Rt)[:, sf:]).mean((0, 1)))
    np.testing.assert_allclose(pj["rotation_deg"], rot, rtol=1e-9)

    s = smoothness(P, Q, FPS, sf)
    for prefix, js in (("", ALL), ("legs_", LEGS), ("upper_body_", UPPER), ("head_and_hands_", [15, 20, 21])):
        a = 100 * _mean_norm(lambda t: _diff(pp, t, 2), 2, sf, T, js)
        ga = 100 * _mean_norm(lambda t: _diff(pt, t, 2), 2, sf, T, js)
        j = _mean_norm(lambda t: _diff(pp, t, 3), 3, sf, T, js) / 1000
        gj = _mean_norm(lambda t: _diff(pt, t, 3), 3, sf, T, js) / 1000
        for key, value in {"acceleration_cm_s2": a, "gt_acceleration_cm_s2": ga, "acceleration_ratio": a / ga,
                           "jitter_km_s3": j, "gt_jitter_km_s3": gj, "jitter_ratio": j / gj}.items():  # fmt: skip
            assert s[prefix + key] == pytest.approx(value, rel=1e-9), prefix + key


def test_body_parts_are_the_readme_joint_indices():
    assert BODY_PARTS == {"legs": tuple(LEGS), "upper_body": tuple(UPPER), "head_and_hands": (15, 20, 21)}


def test_interval_coverage_is_the_order_statistic_rule():
    rng = np.random.default_rng(1)
    S = 20  # k = max(1, floor(21 * 0.05)) = 1: the sample range
    x, y = rng.normal(size=(50, S, 22, 3)), rng.normal(size=(50, 22, 3))
    c = interval_coverage(torch.tensor(x), torch.tensor(y), 0.9)
    lo, hi = x.min(1), x.max(1)
    inside = (y >= lo) & (y <= hi)
    assert c.fraction() == pytest.approx(inside.mean(), abs=1e-15)
    for part, js in (("legs", LEGS), ("upper_body", UPPER), ("head_and_hands", [15, 20, 21]), ("all", ALL)):
        assert c.by_body_part()[part] == pytest.approx(inside[:, js].mean(), abs=1e-15)
        assert c.width_by_body_part()[part] == pytest.approx((hi - lo)[:, js].mean(), rel=1e-12)
    c = interval_coverage(torch.tensor(x), torch.tensor(y), 0.8)  # S = 20: k = floor(21 * 0.1) = 2
    xs = np.sort(x, axis=1)
    assert c.fraction() == pytest.approx(((y >= xs[:, 1]) & (y <= xs[:, S - 2])).mean(), abs=1e-15)


@pytest.mark.parametrize("S, level", [(5, 0.9), (20, 0.9), (39, 0.9), (50, 0.9), (20, 0.5)])
def test_a_calibrated_sampler_scores_the_expectation(S, level):
    """The truth drawn from the samples' law: coverage within 4 binomial standard errors of (S+1-2k)/(S+1)."""
    k = max(1, math.floor(round((S + 1) * (1 - level) / 2, 9)))
    expected = (S + 1 - 2 * k) / (S + 1)
    assert expected_interval_coverage(S, level) == pytest.approx(expected, abs=1e-15)
    rng = np.random.default_rng(S)
    x, y = rng.exponential(size=(1500, S, 22, 3)), rng.exponential(size=(1500, 22, 3))
    n = y.size
    got = interval_coverage(torch.tensor(x), torch.tensor(y), level).fraction()
    assert abs(got - expected) < 4 * math.sqrt(expected * (1 - expected) / n)


def _poses(*lead, T=6):
    x = torch.eye(4, dtype=torch.float64).expand(*lead, T, 22, 4, 4).clone()
    x[..., :3, 3] = torch.randn(*lead, T, 22, 3, dtype=torch.float64)
    return x


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: evaluate_poses(_poses(0), _poses(0)), "predicted is empty"),
        (lambda: per_joint_errors(_poses(0), _poses(0)), "predicted is empty"),
        (lambda: smoothness(_poses(0), _poses(0)), "predicted is empty"),
        (lambda: smoothness(_poses(2), _poses(2)[:0]), "target is empty"),
        (lambda: interval_coverage(_poses(0, 5), _poses(0)), "truth is empty"),
        (lambda: evaluate_poses(_poses(2), _poses(2), joints=()), "joints must be a non-empty"),
        (lambda: evaluate_poses(_poses(2), _poses(2), legs=()), "legs must be a non-empty"),
        (lambda: evaluate_poses(_poses(2), _poses(2), joints=(22,)), "joints must be"),
        (lambda: evaluate_poses(_poses(2), _poses(2), fps=float("nan")), "fps must be positive"),
        (lambda: evaluate_poses(_poses(2), _poses(2), fps=float("inf")), "fps must be positive"),
        (lambda: per_joint_errors(_poses(2), _poses(2), fps=-30.0), "fps must be positive"),
        (lambda: per_joint_errors(_poses(2), _poses(2), fps=float("nan")), "fps must be positive"),
        (lambda: smoothness(_poses(2), _poses(2), fps=float("inf")), "fps must be positive"),
        (lambda: evaluate_poses(_poses(2), _poses(2), start_frame=2.0), "start_frame must be an integer"),
        (lambda: evaluate_poses(_poses(2), _poses(2), start_frame=True), "start_frame must be an integer"),
        (lambda: smoothness(_poses(2), _poses(3)), "target's leading axes"),
        (lambda: smoothness(_poses(4, 2), _poses(3)), "target's leading axes"),
    ],
)
def test_empty_and_bad_inputs_are_errors_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_nan_inputs_are_errors_and_samples_broadcast_to_their_truth():
    p = _poses(2)
    p[1, 3, 7, 0, 3] = float("nan")  # a position: what smoothness reads
    with pytest.raises(ValueError, match="predicted contains NaN"):
        evaluate_poses(p, _poses(2))
    with pytest.raises(ValueError, match="target contains NaN"):
        smoothness(_poses(2), p)
    truth = _poses(2)
    samples = _poses(4, 2)
    s = smoothness(samples, truth)  # S samples of the same 2 windows: allowed
    assert s["gt_acceleration_cm_s2"] == pytest.approx(smoothness(truth, truth)["acceleration_cm_s2"])
