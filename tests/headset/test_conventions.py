"""Device conventions: round trips, handedness (a left controller raised ends on the SMPL left, +X), the
quaternion forms of the change of basis, turning left, and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from hmdlib.data.preprocess import heading_angle
from hmdlib.errors import ConfigError
from hmdlib.geometry import se3, so3
from hmdlib.headset import (
    CONVENTIONS,
    DEFAULT_OFFSETS,
    HeadsetInputError,
    TrackerOffsets,
    device_to_smpl,
    get_convention,
    pose_from_position_quaternion,
    pose_to_position_quaternion,
    smpl_to_device,
)
from hmdlib.skeleton.smpl22 import LEFT_WRIST, RIGHT_WRIST

F64 = torch.float64


def _random_poses(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    R = so3.exp(3 * torch.randn(n, 3, generator=g, dtype=F64))
    t = torch.randn(n, 3, generator=g, dtype=F64)
    return se3.from_rotation_translation(R, t)


@pytest.mark.parametrize("name", list(CONVENTIONS))
def test_round_trip_and_proper_rotations(name):
    T = _random_poses(64)
    S = device_to_smpl(T, name)
    assert torch.allclose(smpl_to_device(S, name), T, atol=1e-12)
    assert torch.allclose(torch.linalg.det(S[..., :3, :3]), torch.ones(64, dtype=F64), atol=1e-12)
    # a change of basis keeps distances and composes: f(A B) = f(A) f(B)
    A, B = T[:32], T[32:]
    assert torch.allclose(
        device_to_smpl(A @ B, name), device_to_smpl(A, name) @ device_to_smpl(B, name), atol=1e-12
    )
    p, q = pose_to_position_quaternion(T)
    assert torch.allclose(pose_from_position_quaternion(p, q), T, atol=1e-12)


def test_determinants_and_names():
    assert get_convention("unity").determinant == -1.0
    assert get_convention("OpenXR").determinant == 1.0
    assert get_convention("smpl") is CONVENTIONS["hmdlib"]
    with pytest.raises(ConfigError, match="unknown headset convention 'steamvr'"):
        get_convention("steamvr")


@pytest.mark.parametrize(
    "name, flip", [("unity", torch.tensor([1.0, -1, -1, 1])), ("openxr", torch.tensor([-1.0, 1, -1, 1]))]
)
def test_quaternion_form_of_the_basis_change(name, flip):
    """Unity (x, y, z, w) -> (x, -y, -z, w), OpenXR -> (-x, y, -z, w): the closed forms of S R S."""
    g = torch.Generator().manual_seed(1)
    q = torch.randn(16, 4, generator=g, dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    T = pose_from_position_quaternion(torch.zeros(16, 3, dtype=F64), q)
    _, q_smpl = pose_to_position_quaternion(device_to_smpl(T, name))
    expected = q * flip.to(F64)
    expected = torch.where(expected[:, 3:] < 0, -expected, expected)
    assert torch.allclose(q_smpl, expected, atol=1e-12)


# a person standing at the device origin, facing the device's forward, left controller raised overhead
_RAISED = {  # convention: (forward, right) in device coordinates
    "unity": (torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0])),
    "openxr": (torch.tensor([0.0, 0, -1]), torch.tensor([1.0, 0, 0])),
}


@pytest.mark.parametrize("name", ["unity", "openxr"])
def test_left_controller_raised_becomes_the_smpl_left_wrist(name):
    forward, right = (v.to(F64) for v in _RAISED[name])
    up = torch.tensor([0.0, 1, 0], dtype=F64)
    left_hand = 1.8 * up - 0.3 * right + 0.2 * forward  # raised, on the user's left
    right_hand = 0.9 * up + 0.3 * right + 0.2 * forward  # down, on the user's right
    head = 1.6 * up
    positions = torch.stack([head, left_hand, right_hand])
    T = pose_from_position_quaternion(positions, torch.tensor([0.0, 0, 0, 1], dtype=F64).expand(3, 4))
    smpl = device_to_smpl(T, name)
    body_joints = {LEFT_WRIST: smpl[1], RIGHT_WRIST: smpl[2]}
    assert body_joints[LEFT_WRIST][0, 3] > 0.25  # +X: the body's left
    assert body_joints[RIGHT_WRIST][0, 3] < -0.25
    assert body_joints[LEFT_WRIST][1, 3] > body_joints[RIGHT_WRIST][1, 3] + 0.8  # the left one is raised
    assert smpl[1, 2, 3] > 0.15  # in front of the body: +Z


def test_turning_left_is_turning_left():
    """Unity's Quaternion.Euler(0, -90, 0) and OpenXR's +90 degrees about Y face the user's left; in SMPL the
    head then faces +X (heading +90 degrees)."""
    s = math.sqrt(0.5)
    for name, q in (("unity", [0.0, -s, 0.0, s]), ("openxr", [0.0, s, 0.0, s])):
        T = pose_from_position_quaternion(torch.zeros(3, dtype=F64), torch.tensor(q, dtype=F64))
        smpl = device_to_smpl(T, name)
        assert torch.allclose(smpl[:3, 2], torch.tensor([1.0, 0, 0], dtype=F64), atol=1e-12), name
        assert heading_angle(smpl[:3, :3]).item() == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("name", ["openxr", "unity"])
def test_grip_pose_of_a_t_pose_gives_identity_wrists(name):
    """The OpenXR grip axes (+X out of the left palm / the back of the right hand, -Z towards the thumb) of
    a body in the SMPL T-pose (palms down, thumbs forward), built in device coordinates from their physical
    meaning, give the T-pose's wrist rotations (the identity) with the default offsets."""
    conv = get_convention(name)
    S = torch.diag(torch.tensor(conv.basis, dtype=F64))  # device <-> SMPL coordinates (S = S^-1)
    down, up, thumb = (torch.tensor(v, dtype=F64) for v in ([0, -1.0, 0], [0, 1.0, 0], [0, 0, 1.0]))
    for k, x_axis in ((1, down), (2, up)):  # left: +X out of the palm (down); right: out of the back (up)
        z_axis = -thumb  # -Z towards the thumb
        # grip axes in SMPL coordinates (a right-handed OpenXR frame): Y = Z x X
        X, Z = x_axis, z_axis
        Y = torch.linalg.cross(Z, X)
        if conv.name == "unity":  # Unity's grip: OpenXR's with its z flipped (x, y, -z) in local axes too
            axes = torch.stack([S @ X, S @ Y, -(S @ Z)], -1)
        else:
            axes = torch.stack([S @ X, S @ Y, S @ Z], -1)
        T = se3.from_rotation_translation(axes, torch.zeros(3, dtype=F64))
        assert torch.det(axes) > 0
        smpl = device_to_smpl(T, name)
        wrist = smpl @ DEFAULT_OFFSETS.stacked()[k]
        assert torch.allclose(wrist[:3, :3], torch.eye(3, dtype=F64), atol=1e-12), (name, k)


def test_offsets_round_trip_and_json():
    joints = _random_poses(12).reshape(4, 3, 4, 4)
    trackers = DEFAULT_OFFSETS.joint_to_tracker(joints)
    assert torch.allclose(DEFAULT_OFFSETS.tracker_to_joint(trackers), joints, atol=1e-12)
    again = TrackerOffsets.from_dict(DEFAULT_OFFSETS.to_dict())
    assert torch.allclose(again.stacked(), DEFAULT_OFFSETS.stacked(), atol=1e-12)
    assert torch.equal(TrackerOffsets.from_dict({}).stacked(), DEFAULT_OFFSETS.stacked())
    with pytest.raises(HeadsetInputError, match="unknown trackers"):
        TrackerOffsets.from_dict({"hips": {}})
    # the wrist is 7 cm from the grip centroid
    assert DEFAULT_OFFSETS.left[:3, 3].norm().item() == pytest.approx(math.hypot(0.03, 0.07))


def test_offsets_from_a_json_file(tmp_path):
    import json

    path = tmp_path / "offsets.json"
    path.write_text(json.dumps({"left": {"position": [0.0, 0.05, 0.0]}}))
    offsets = TrackerOffsets.from_json(path)
    assert torch.equal(
        offsets.left,
        torch.eye(4, dtype=F64).index_put_((torch.tensor(1), torch.tensor(3)), torch.tensor(0.05, dtype=F64)),
    )
    assert torch.equal(offsets.right, DEFAULT_OFFSETS.right)
    path.write_text("{not json")
    with pytest.raises(HeadsetInputError, match="cannot read the offsets"):
        TrackerOffsets.from_json(path)


def test_bad_input_is_named():
    with pytest.raises(HeadsetInputError, match=r"position must have shape \[\.\.\., 3\]"):
        pose_from_position_quaternion(torch.zeros(2), torch.tensor([0.0, 0, 0, 1]))
    with pytest.raises(HeadsetInputError, match=r"quaternion must have shape"):
        pose_from_position_quaternion(torch.zeros(3), torch.tensor([0.0, 0, 1]))
    with pytest.raises(HeadsetInputError, match="norm 2.000000, not 1"):
        pose_from_position_quaternion(torch.zeros(3), torch.tensor([0.0, 0, 0, 2]))
    with pytest.raises(HeadsetInputError, match="NaN"):
        pose_from_position_quaternion(torch.tensor([0.0, math.nan, 0]), torch.tensor([0.0, 0, 0, 1]))
    with pytest.raises(HeadsetInputError, match=r"\[\.\.\., 4, 4\]"):
        device_to_smpl(torch.eye(3), "unity")
    # within the tolerance: accepted and normalised
    T = pose_from_position_quaternion(torch.zeros(3), torch.tensor([0.0, 0, 0, 1.0005]))
    assert torch.allclose(T, torch.eye(4, dtype=T.dtype))
