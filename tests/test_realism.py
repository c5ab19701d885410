"""Realism statistics: known answers on constructed motion, the classifier two-sample test's calibration."""

import numpy as np
import pytest

from hmdlib.data.synthetic import generate_sequence
from hmdlib.evaluation import realism
from hmdlib.skeleton import REST_JOINTS


def _still(T=40) -> np.ndarray:
    x = np.repeat(REST_JOINTS[None], T, 0).copy()
    x[..., 1] -= x[:, [7, 8, 10, 11], 1].min()
    return x


def test_joint_speeds_of_a_uniform_translation():
    x = _still()
    x += np.arange(len(x))[:, None, None] * np.array([0.02, 0.0, 0.0])  # 0.02 m per frame at 30 Hz
    np.testing.assert_allclose(realism.joint_speeds(x, 30.0), 0.6)


def test_foot_skating_zero_when_planted_and_equal_to_slide_speed():
    x = _still()
    assert realism.foot_skating(x, 30.0, floor=0.0)["mean_speed"] == 0.0
    slide = x + np.arange(len(x))[:, None, None] * np.array([0.0, 0.0, 0.01])
    out = realism.foot_skating(slide, 30.0, floor=0.0)
    assert out["contact_fraction"] > 0 and out["mean_speed"] == pytest.approx(0.3)
    lifted = x + np.array([0.0, 0.1, 0.0])
    assert realism.foot_skating(lifted, 30.0, floor=0.0)["contact_frames"] == 0


def test_hinge_angles_straight_and_right_angle():
    x = _still(2)
    a = realism.hinge_angles(x)
    assert a["left_knee"][0] < np.radians(15)  # the rest leg is nearly straight
    bent = x.copy()
    knee, ankle = bent[1, 4], bent[1, 7]
    bent[1, 7] = knee + np.array([0.0, 0.0, -np.linalg.norm(ankle - knee)])  # shank horizontal, backwards
    assert realism.hinge_angles(bent)["left_knee"][1] == pytest.approx(np.pi / 2, abs=np.radians(8))


def test_window_features_invariant_to_position_and_heading():
    x = generate_sequence(3.0, 0, activities=["walk"]).joint_positions().numpy().astype(np.float64)
    a = np.radians(70)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    y = x @ Ry.T + np.array([3.0, 0.0, -2.0])
    np.testing.assert_allclose(realism.window_features(x, 30.0), realism.window_features(y, 30.0), atol=1e-6)


def test_two_sample_accuracy_is_calibrated():
    rng = np.random.default_rng(0)
    same = realism.two_sample_accuracy(rng.normal(size=(300, 5)), rng.normal(size=(300, 5)))
    assert abs(same["accuracy"] - 0.5) < 0.08
    apart = realism.two_sample_accuracy(rng.normal(size=(300, 5)), rng.normal(size=(300, 5)) + 3.0)
    assert apart["accuracy"] > 0.97


@pytest.mark.real_data
def test_foot_skating_of_real_mocap_is_small(shared_data):
    from hmdlib.data.bvh import load_bvh

    seq = load_bvh(shared_data / "cmu" / "02_01.bvh")
    x = seq.joint_positions().numpy()[::4].astype(np.float64)
    out = realism.foot_skating(x, 30.0)
    assert out["contact_frames"] > 0 and out["mean_speed"] < 0.3
