"""The synthetic motion world: determinism, factors, human limits, smoothness, foot contact, ambiguity."""

import numpy as np
import pytest
import torch

from hmdlib.data.motion import MotionSequence
from hmdlib.data.synthetic import (
    ACTIVITY_NAMES,
    BLEND_SECONDS,
    JOINT_ANGLE_LIMITS_DEG,
    generate_dataset,
    generate_sequence,
    heel_positions,
    mirror_angles,
)
from hmdlib.errors import ConfigError
from hmdlib.geometry import so3
from hmdlib.skeleton import HEAD_AND_HANDS, JOINT_NAMES, LEGS

FPS = 30.0


@pytest.fixture(scope="module")
def mixed() -> list[MotionSequence]:
    """Random activity chains: every activity and many transitions."""
    return [generate_sequence(30.0, seed) for seed in range(5)]


@pytest.fixture(scope="module")
def every_activity() -> MotionSequence:
    return generate_sequence(60.0, 11, activities=list(ACTIVITY_NAMES))


def _limit_for(name: str) -> float:
    for key in (
        "spine",
        "collar",
        "shoulder",
        "elbow",
        "wrist",
        "hip",
        "knee",
        "ankle",
        "foot",
        "neck",
        "head",
    ):
        if key in name:
            return JOINT_ANGLE_LIMITS_DEG[key]
    return JOINT_ANGLE_LIMITS_DEG["pelvis"]


def _heading_free_pelvis(seq: MotionSequence) -> torch.Tensor:
    """Pelvis rotation with the heading (yaw of its forward axis) removed."""
    R = seq.local_rotations[:, 0].double()
    yaw = torch.atan2(R[:, 0, 2], R[:, 2, 2])
    c, s = torch.cos(-yaw), torch.sin(-yaw)
    Ry = torch.zeros(len(yaw), 3, 3, dtype=R.dtype)
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = c, s, 1, -s, c
    return Ry @ R


def test_deterministic_by_seed():
    a, b, c = generate_sequence(12.0, 7), generate_sequence(12.0, 7), generate_sequence(12.0, 8)
    assert torch.equal(a.local_rotations, b.local_rotations) and torch.equal(a.root_position, b.root_position)
    assert all(np.array_equal(a.factors[k], b.factors[k]) for k in a.factors)
    assert not torch.allclose(a.root_position, c.root_position)


def test_shapes_factors_and_provenance(every_activity):
    seq = every_activity
    T = int(round(60.0 * FPS))
    assert seq.local_rotations.shape == (T, 22, 3, 3) and seq.local_rotations.dtype == torch.float32
    assert seq.root_position.shape == (T, 3) and seq.fps == FPS
    assert seq.provenance.source == "synthetic" and seq.provenance.licence == "MIT (generated)"
    f = seq.factors
    for key in ("activity", "phase", "stance_leg", "acting_leg", "acting_hand", "speed", "contact_left"):
        assert f[key].shape == (T,)
    assert set(np.unique(f["activity"])) == set(range(len(ACTIVITY_NAMES)))  # all played, in order
    assert f["phase"].min() >= 0 and f["phase"].max() < 1
    assert set(np.unique(f["stance_leg"])) <= {-1, 0, 1} and set(np.unique(f["acting_leg"])) <= {-1, 0, 1}
    assert set(np.unique(f["acting_hand"])) <= {-1, 0, 1, 2}
    walk = f["activity"] == ACTIVITY_NAMES.index("walk")
    run = f["activity"] == ACTIVITY_NAMES.index("run")
    assert 0.6 < np.median(f["speed"][walk]) < 2.0 and 1.8 < np.median(f["speed"][run]) < 4.5
    assert np.median(f["speed"][f["activity"] == 0]) < 0.05  # standing stays put
    legs = np.isin(f["activity"], [ACTIVITY_NAMES.index("kick"), ACTIVITY_NAMES.index("leg_raise")])
    assert (f["acting_leg"][legs] >= 0).all() and (f["acting_leg"][~legs] == -1).all()
    # rotations are rotations
    R = seq.local_rotations.double()
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-5)


def test_joint_angles_within_human_limits(mixed):
    for seq in mixed:
        ang = torch.rad2deg(so3.geodesic_angle(seq.local_rotations.double()))  # [T, 22]
        ang[:, 0] = torch.rad2deg(so3.geodesic_angle(_heading_free_pelvis(seq)))
        for j, name in enumerate(JOINT_NAMES):
            assert ang[:, j].max() <= _limit_for(name), f"{name}: {ang[:, j].max():.1f} deg"
        # hinges never bend backwards: a knee's shank swings back (-Z), an elbow's forearm forward
        R = seq.local_rotations.double()
        for knee in (4, 5):
            assert (torch.asin(R[:, knee, 2, 1].clamp(-1, 1)) >= -np.radians(5)).all()


def _angular_speed(seq: MotionSequence) -> torch.Tensor:
    R = seq.local_rotations.double()
    return so3.geodesic_angle(R[:-1], R[1:]) * seq.fps  # [T-1, 22] rad/s


def test_time_smooth_including_transitions(mixed):
    for seq in mixed:
        w = _angular_speed(seq)
        assert w.max() < 20.0, f"angular speed {w.max():.1f} rad/s"  # a kick's knee snap peaks near 15-20
        R = seq.local_rotations.double()
        # angular acceleration from second differences of the rotation vector between frames
        d1 = so3.log(R[:-1].transpose(-1, -2) @ R[1:])
        acc = (d1[1:] - d1[:-1]).norm(dim=-1) * seq.fps**2
        assert acc.max() < 400.0, f"angular acceleration {acc.max():.0f} rad/s^2"
        # around transitions the motion is no jerkier than elsewhere in the same sequence
        seg = seq.factors["segment"]
        boundary = np.flatnonzero(np.diff(seg) != 0)
        near = np.zeros(len(acc), bool)
        for b in boundary:
            near[max(b - int(BLEND_SECONDS * seq.fps), 0) : b + int(BLEND_SECONDS * seq.fps)] = True
        if near.any() and (~near).any():
            assert acc[near].max() <= 1.5 * acc[~near].max() + 50.0
        root_speed = (seq.root_position[1:] - seq.root_position[:-1]).norm(dim=-1) * seq.fps
        assert root_speed.max() < 6.0


def test_feet_plant_without_sinking(mixed):
    for seq in mixed:
        x = seq.joint_positions().double()
        feet = x[:, [7, 8, 10, 11], 1]
        assert feet.min() >= -0.01  # no sinking
        run = (seq.factors["activity"] == ACTIVITY_NAMES.index("run")).astype(float)
        near_run = np.convolve(run, np.ones(2 * int(BLEND_SECONDS * seq.fps) + 1), mode="same") > 0
        no_flight = ~near_run
        heels = torch.as_tensor(heel_positions(seq.global_poses().double())[..., 1])
        floor_points = torch.cat([heels, x[:, [10, 11], 1]], 1)  # virtual heels and foot joints
        assert floor_points.min() >= -0.002
        assert (floor_points.min(1).values[torch.as_tensor(no_flight)].abs() < 0.002).all()  # on the floor
        # the stance foot of a walk in single support, and both feet while standing, do not slide
        f = seq.factors
        v = (x[1:, :, [0, 2]] - x[:-1, :, [0, 2]]).norm(dim=-1) * seq.fps  # [T-1, 22]
        ph = f["phase"][1:]
        change = np.r_[0.0, (np.diff(f["segment"]) != 0).astype(float)]
        steady = np.convolve(change, np.ones(2 * int(BLEND_SECONDS * seq.fps) + 3), mode="same")[1:] == 0
        single = (f["activity"][1:] == ACTIVITY_NAMES.index("walk")) & steady
        left = single & (ph > 0.15) & (ph < 0.45)
        right = single & (((ph + 0.5) % 1 > 0.15) & ((ph + 0.5) % 1 < 0.45))
        if left.any():
            assert v[torch.as_tensor(left), 10].max() < 0.05
        if right.any():
            assert v[torch.as_tensor(right), 11].max() < 0.05
        stand = (f["activity"][1:] == 0) & steady
        if stand.any():
            assert v[torch.as_tensor(stand)][:, [10, 11]].max() < 0.1


def test_left_and_right_kicks_look_the_same_from_the_headset():
    left = generate_sequence(10.0, 3, activities=["kick:left"]).joint_positions().double()
    right = generate_sequence(10.0, 3, activities=["kick:right"]).joint_positions().double()
    hh = (left[:, list(HEAD_AND_HANDS)] - right[:, list(HEAD_AND_HANDS)]).norm(dim=-1)
    legs = (left[:, list(LEGS)] - right[:, list(LEGS)]).norm(dim=-1)
    assert hh.max() < 0.01  # the SMPL skeleton is only nearly symmetric: millimetres
    assert legs.max() > 0.3


def test_arm_swing_follows_the_gait_phase():
    seq = generate_sequence(20.0, 5, activities=["walk"])
    x = seq.joint_positions().double()
    R0 = seq.local_rotations[:, 0].double()
    fwd = R0[:, :, 2]  # pelvis forward axis
    rel = x - x[:, :1]
    wrist_fwd = (rel[:, 20] * fwd).sum(-1)
    ankle_fwd = (rel[:, 7] * fwd).sum(-1)
    r = np.corrcoef(wrist_fwd.numpy(), ankle_fwd.numpy())[0, 1]
    assert r < -0.5  # left hand forward when the left foot is back
    # head bob has twice the stride frequency: its spectrum peaks at 2 x cadence
    h = x[:, 15, 1].numpy()
    k = int(seq.fps)  # remove the slow trend (step length varies over seconds) around the bob
    h = (h - np.convolve(np.pad(h, k // 2, mode="edge"), np.ones(k) / k, mode="same")[k // 2 : -(k // 2)])[
        k:-k
    ]
    spec = np.abs(np.fft.rfft(h))
    freqs = np.fft.rfftfreq(len(h), 1 / seq.fps)
    cadence = np.median(np.diff(np.unwrap(2 * np.pi * seq.factors["phase"]))) * seq.fps / (2 * np.pi)
    assert abs(freqs[spec[1:].argmax() + 1] - 2 * cadence) < 0.25


def test_mirror_is_an_involution():
    a = np.random.default_rng(0).normal(size=(5, 22, 4))
    np.testing.assert_allclose(mirror_angles(mirror_angles(a)), a)


def test_generate_dataset_sizes_and_determinism():
    data = generate_dataset(minutes=2.0, seed=1, sequence_seconds=(20, 40))
    total = sum(s.duration for s in data)
    assert abs(total - 120.0) < 1.0
    assert all(s.duration <= 40.0 + 1e-6 for s in data) and all(s.duration >= 20 - 1e-6 for s in data[:-1])
    again = generate_dataset(minutes=2.0, seed=1, sequence_seconds=(20, 40))
    assert [s.name for s in data] == [s.name for s in again]
    assert torch.equal(data[0].root_position, again[0].root_position)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"duration_s": -1.0, "seed": 0},
        {"duration_s": 5.0, "seed": 0, "fps": 0.0},
        {"duration_s": 5.0, "seed": 0, "activities": ["moonwalk"]},
        {"duration_s": 5.0, "seed": 0, "activities": ["walk:left"]},
        {"duration_s": 5.0, "seed": 0, "activities": ["kick:both"]},
        {"duration_s": 5.0, "seed": 0, "activities": []},
    ],
)
def test_bad_arguments_raise_config_error(kwargs):
    with pytest.raises(ConfigError):
        generate_sequence(**kwargs)
