import pytest
import torch

from hmdlib.evaluation.ambiguity import ankle_gap
from hmdlib.skeleton import forward_kinematics
from hmdlib.skeleton.smpl22 import LEFT_ANKLE, RIGHT_ANKLE


def test_ankle_gap_is_left_minus_right_height_for_poses_and_positions():
    poses = torch.eye(4).expand(3, 22, 4, 4).clone()
    poses[:, :, :3, 3] = torch.randn(3, 22, 3)
    poses[0, LEFT_ANKLE, 1, 3] = poses[0, RIGHT_ANKLE, 1, 3] + 0.3  # left foot 30 cm up
    poses[1, RIGHT_ANKLE, 1, 3] = poses[1, LEFT_ANKLE, 1, 3] + 0.3  # right foot 30 cm up
    gap = ankle_gap(poses)
    assert gap.shape == (3,)
    assert gap[0].item() == pytest.approx(0.3, abs=1e-6) and gap[1].item() == pytest.approx(-0.3, abs=1e-6)
    torch.testing.assert_close(ankle_gap(poses[..., :3, 3]), gap)  # positions [.., 22, 3] give the same


def test_ankle_gap_of_the_rest_pose_is_zero_and_bad_shapes_are_named():
    rest = forward_kinematics(torch.eye(3).expand(22, 3, 3))
    assert abs(float(ankle_gap(rest))) < 0.01  # the SMPL mean skeleton stands with its feet level (within a centimetre)
    with pytest.raises(ValueError, match=r"got \(4, 21, 4, 4\)"):
        ankle_gap(torch.zeros(4, 21, 4, 4))
