"""The synthetic world's ground truth of ambiguity: bodies that share one head and hands."""

import pytest
import torch

from hmdlib.data import prepare_synthetic
from hmdlib.data.synthetic import ACTIVITY_NAMES, generate_sequence
from hmdlib.data.synthetic_truth import headset_alternatives
from hmdlib.errors import MotionDataError
from hmdlib.evaluation.ambiguity import score_alternatives
from hmdlib.skeleton import HEAD_AND_HANDS, LEGS


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    data = prepare_synthetic(minutes=4, seed=0, cache_dir=tmp_path_factory.mktemp("cache"))
    windows = data.train  # most of the sequences (the test split of 4 minutes may hold no kick)
    factors = windows.batch(torch.arange(len(windows))).factors
    assert (factors["activity"] == ACTIVITY_NAMES.index("kick")).any()
    return windows, factors


def _frames(factors, activity, n=40):
    w, t = (factors["activity"] == ACTIVITY_NAMES.index(activity)).nonzero(as_tuple=True)
    keep = torch.linspace(0, len(w) - 1, min(n, len(w))).round().long()
    return w[keep], t[keep]


def test_mirroring_changes_only_the_legs_of_kicks_and_leg_raises():
    plain = generate_sequence(20.0, 3, activities=["stand", "kick", "walk"])
    mirrored = generate_sequence(20.0, 3, activities=["stand", "kick", "walk"], mirror_acting_legs=True)
    acting = torch.as_tensor(plain.factors["acting_leg"])
    assert torch.equal(torch.as_tensor(mirrored.factors["acting_leg"])[acting >= 0], 1 - acting[acting >= 0])
    upper = [3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21]  # spine, neck, head, arms: drawn the same
    assert torch.allclose(plain.local_rotations[:, upper], mirrored.local_rotations[:, upper], atol=1e-6)
    kicking = acting >= 0
    assert (plain.local_rotations[kicking][:, LEGS] - mirrored.local_rotations[kicking][:, LEGS]).abs().max() > 0.1


def test_where_no_leg_acts_the_alternative_is_the_truth(world):
    test, factors = world
    w, t = _frames(factors, "walk")
    alt = headset_alternatives(test, w, t)
    assert (alt.bodies[:, 0] - alt.bodies[:, 1])[..., :3, 3].abs().max() < 1e-4
    assert not alt.ambiguous.any() and alt.consistent.all()


def test_a_kick_has_a_second_body_with_the_same_head_and_hands(world):
    test, factors = world
    w, t = _frames(factors, "kick")
    alt = headset_alternatives(test, w, t)
    truth = test.batch(w).global_poses[torch.arange(len(w)), t]
    assert torch.equal(alt.bodies[:, 0], truth)
    consistent = alt.consistent
    assert consistent.float().mean() > 0.8  # except where a kick blends into a walk
    hh = list(HEAD_AND_HANDS)
    gap = (alt.bodies[consistent, 0][:, hh, :3, 3] - alt.bodies[consistent, 1][:, hh, :3, 3]).norm(dim=-1)
    assert gap.max() < 0.01
    assert alt.legs_gap[alt.ambiguous].median() > 0.05


def test_bad_frames_and_foreign_windows_are_clear_errors(world):
    test, _ = world
    with pytest.raises(MotionDataError, match="frame_index"):
        headset_alternatives(test, [0], [test.length])
    with pytest.raises(MotionDataError, match="one shape"):
        headset_alternatives(test, [0, 1], [3])


def test_scores_of_a_sampler_on_both_alternatives_and_on_one():
    torch.manual_seed(0)
    alternatives = torch.zeros(10, 2, 22, 3)
    alternatives[:, 1, LEGS, 0] = 0.4  # the second body's legs 40 cm to the side
    half = torch.cat([alternatives[:, 0].expand(50, -1, -1, -1), alternatives[:, 1].expand(50, -1, -1, -1)])
    both = score_alternatives(half + 0.001 * torch.randn_like(half), alternatives)
    assert both["mean_minority_share"] == pytest.approx(0.5) and both["both_covered"] == 1.0
    assert both["mean_spread"] == pytest.approx(both["mean_true_spread"], rel=0.02)
    one = score_alternatives(alternatives[:, 0].expand(100, -1, -1, -1).clone(), alternatives)
    assert one["mean_minority_share"] == 0.0 and one["both_covered"] == 0.0 and one["mean_spread"] == 0.0
    assert both["mean_true_spread"] == pytest.approx(0.2)
    with pytest.raises(ValueError):
        score_alternatives(half[:, :5], alternatives)
