"""SMPL-22 skeleton and the package's one forward kinematics (LevelKinematics, forward_kinematics), against
the naive 4x4-product-per-joint reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmdlib.errors import MotionDataError
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import (
    HEAD_AND_HANDS,
    JOINT_NAMES,
    LEGS,
    LOWER_BODY,
    NUM_JOINTS,
    PARENTS,
    REST_JOINTS,
    UPPER_BODY,
    LevelKinematics,
    Skeleton,
    forward_kinematics,
    forward_kinematics_naive,
    global_to_local_rotations,
    joint_index,
    load_rest_joints,
)


def _random_pose(batch, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    R = so3.exp(torch.randn(*batch, NUM_JOINTS, 3, dtype=torch.float64, generator=gen)).to(dtype)
    root = torch.randn(*batch, 3, dtype=torch.float64, generator=gen).to(dtype)
    return R, root


def test_topology_and_index_sets():
    assert len(JOINT_NAMES) == len(PARENTS) == NUM_JOINTS == 22
    assert PARENTS == (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
    assert [JOINT_NAMES[j] for j in HEAD_AND_HANDS] == ["head", "left_wrist", "right_wrist"]
    assert HEAD_AND_HANDS == (15, 20, 21) and joint_index("head") == 15
    assert [JOINT_NAMES[j] for j in LEGS] == [
        "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_foot", "right_foot",
    ]  # fmt: skip
    assert sorted(LOWER_BODY + UPPER_BODY) == list(range(22))
    # left joints are on +X (the body's left), head above pelvis (Y up)
    for j, name in enumerate(JOINT_NAMES):
        if name.startswith("left_"):
            assert (
                REST_JOINTS[j, 0] > 0 and REST_JOINTS[JOINT_NAMES.index(name.replace("left", "right")), 0] < 0
            )
    assert REST_JOINTS[15, 1] > REST_JOINTS[0, 1] > REST_JOINTS[10, 1]
    levels = Skeleton.smpl_mean().levels
    assert (
        sorted(j for lv in levels for j in lv) == list(range(22)) and len(levels) == 8
    )  # depth of the wrists
    with pytest.raises(MotionDataError, match="unknown SMPL joint"):
        joint_index("tail")


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fk_matches_naive(batch, dtype):
    R, root = _random_pose(batch, dtype)
    T = forward_kinematics(R, root)
    assert T.shape == (*batch, 22, 4, 4) and T.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(T, forward_kinematics_naive(R, root), atol=tol, rtol=0)
    # explicit definition: R_j = R_parent Omega_j, bone lengths preserved
    for j, p in enumerate(PARENTS[1:], start=1):
        torch.testing.assert_close(
            se3.rotation(T[..., j, :, :]), se3.rotation(T[..., p, :, :]) @ R[..., j, :, :], atol=tol, rtol=0
        )
    bone = torch.linalg.vector_norm(
        se3.translation(T[..., 1:, :, :]) - se3.translation(T[..., list(PARENTS[1:]), :, :]), dim=-1
    )
    rest_bone = np.linalg.norm(REST_JOINTS[1:] - REST_JOINTS[list(PARENTS[1:])], axis=-1)
    torch.testing.assert_close(
        bone, torch.as_tensor(rest_bone, dtype=dtype).expand_as(bone), atol=tol, rtol=0
    )


def test_fk_root_broadcast_and_default():
    R, _ = _random_pose((4,))
    T = forward_kinematics(R)  # default root: the rest pelvis
    torch.testing.assert_close(se3.translation(T[:, 0]), torch.as_tensor(REST_JOINTS[0]).expand(4, 3))
    root = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(forward_kinematics(R, root), forward_kinematics_naive(R, root.expand(4, 3)))


def test_rest_pose_gives_rest_joints():
    eye = torch.eye(3, dtype=torch.float64).expand(22, 3, 3)
    T = forward_kinematics(eye, torch.as_tensor(REST_JOINTS[0]))
    torch.testing.assert_close(se3.translation(T), torch.as_tensor(REST_JOINTS), atol=1e-15, rtol=0)
    torch.testing.assert_close(se3.rotation(T), eye)


def test_global_to_local_inverts_fk():
    R, root = _random_pose((5, 2))
    T = forward_kinematics(R, root)
    torch.testing.assert_close(global_to_local_rotations(se3.rotation(T)), R, atol=1e-12, rtol=0)


def test_fk_is_left_equivariant():
    """Rotating the root rotates the whole body about the pelvis."""
    R, root = _random_pose((3,))
    g = so3.exp(torch.tensor([0.2, 1.0, -0.4], dtype=torch.float64))
    R2 = R.clone()
    R2[:, 0] = g @ R[:, 0]
    T, T2 = forward_kinematics(R, root), forward_kinematics(R2, root)
    G = se3.from_rotation_translation(g, root - so3.act(g, root))  # rotation about the pelvis position
    torch.testing.assert_close(T2, G[:, None] @ T, atol=1e-12, rtol=0)


def test_gradients_flow_through_fk():
    phi = (0.3 * torch.randn(2, 22, 3, dtype=torch.float64)).requires_grad_()
    root = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)

    def f(phi, root):
        return se3.translation(forward_kinematics(so3.exp(phi), root))

    assert torch.autograd.gradcheck(f, (phi, root))
    # the head's position depends on the spine, not on the legs
    head = f(phi, root)[:, 15].sum()
    (g_phi,) = torch.autograd.grad(head, phi)
    assert torch.all(g_phi[:, [1, 4, 7, 10]] == 0) and torch.all(g_phi[:, [3, 6, 9]].abs().sum(-1) > 0)


def _bottom(blocks):
    row = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=blocks.dtype).expand(*blocks.shape[:-2], 1, 4)
    return torch.cat([blocks, row], -2)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_level_kinematics_blocks_and_gradients_match_naive(batch):
    gen = torch.Generator().manual_seed(0)
    local = so3.exp(torch.randn(*batch, 22, 3, dtype=torch.float64, generator=gen)).requires_grad_()
    root = torch.randn(*batch, 3, dtype=torch.float64, generator=gen).requires_grad_()
    fk = LevelKinematics(Skeleton.smpl_mean())
    got = _bottom(fk(local, root))
    ref = forward_kinematics_naive(local, root)
    torch.testing.assert_close(got, ref, atol=1e-13, rtol=0)
    torch.testing.assert_close(fk.append_bottom_row(fk(local, root)), got, atol=0, rtol=0)
    homogeneous = fk.forward_homogeneous(fk.local_homogeneous(local, root))  # the streaming form
    torch.testing.assert_close(homogeneous, ref, atol=1e-13, rtol=0)
    w = torch.randn(ref.shape, dtype=torch.float64, generator=gen)
    g_got = torch.autograd.grad((got * w).sum(), (local, root))
    g_ref = torch.autograd.grad((ref * w).sum(), (local, root))
    for a, b in zip(g_got, g_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert not dict(fk.state_dict())  # non-persistent buffers only: the decoder's checkpoints are unchanged


def test_fk_on_a_tree_not_sorted_by_depth():
    parents = (-1, 0, 1, 0, 3, 2, 0)  # depth order 0 | 1 3 6 | 2 4 | 5: a permutation is needed
    gen = torch.Generator().manual_seed(1)
    skel = Skeleton(
        torch.randn(7, 3, dtype=torch.float64, generator=gen), parents, tuple(f"j{i}" for i in range(7))
    )
    local = so3.exp(torch.randn(4, 7, 3, dtype=torch.float64, generator=gen))
    root = torch.randn(4, 3, dtype=torch.float64, generator=gen)
    ref = forward_kinematics_naive(local, root, skel)
    torch.testing.assert_close(_bottom(LevelKinematics(skel)(local, root)), ref, atol=1e-13, rtol=0)
    torch.testing.assert_close(forward_kinematics(local, root, skel), ref, atol=1e-13, rtol=0)


def test_fk_keeps_skeletons_apart():
    """forward_kinematics reuses one LevelKinematics per skeleton: two rest shapes of one tree must not mix."""
    R, root = _random_pose((3,))
    tall = Skeleton.from_rest_joints(REST_JOINTS * 1.2)
    for sk in (Skeleton.smpl_mean(), tall, Skeleton.smpl_mean(), tall):
        torch.testing.assert_close(
            forward_kinematics(R, root, sk), forward_kinematics_naive(R, root, sk), atol=1e-12, rtol=0
        )
    rest = forward_kinematics(torch.eye(3, dtype=torch.float64).expand(22, 3, 3), skeleton=tall)
    torch.testing.assert_close(se3.translation(rest), torch.as_tensor(REST_JOINTS * 1.2), atol=1e-12, rtol=0)


@pytest.mark.real_data
def test_load_rest_joints_matches_constant(shared_data):
    path = shared_data / "smpl" / "smpl_neutral_nobetas_J.npz"
    if not path.exists():
        pytest.skip(f"{path} not found")
    sk = load_rest_joints(path)
    np.testing.assert_allclose(sk.rest_joints.numpy(), REST_JOINTS, atol=1e-6, rtol=0)


def test_load_rest_joints_errors(tmp_path):
    good = np.concatenate([REST_JOINTS, np.zeros((2, 3))])
    np.savez(tmp_path / "ok.npz", J=good)
    np.testing.assert_array_equal(load_rest_joints(tmp_path / "ok.npz").rest_joints.numpy(), REST_JOINTS)
    np.savez(tmp_path / "nokey.npz", joints=good)
    with pytest.raises(MotionDataError, match="nokey.npz: no key 'J'"):
        load_rest_joints(tmp_path / "nokey.npz")
    np.savez(tmp_path / "short.npz", J=good[:10])
    with pytest.raises(MotionDataError, match=r"short.npz: 'J' must have shape"):
        load_rest_joints(tmp_path / "short.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(MotionDataError, match="junk.npz: cannot read"):
        load_rest_joints(tmp_path / "junk.npz")
    with pytest.raises(MotionDataError, match="cannot read"):
        load_rest_joints(tmp_path / "missing.npz")


def test_bad_shapes_raise():
    with pytest.raises(MotionDataError, match=r"local_rotations must have shape \[\.\.\., 22, 3, 3\]"):
        forward_kinematics(torch.zeros(21, 3, 3))
    with pytest.raises(MotionDataError, match="local_rotations"):
        forward_kinematics_naive(torch.zeros(22, 3))
    with pytest.raises(MotionDataError, match="root_position must have shape"):
        forward_kinematics(torch.zeros(2, 22, 3, 3), torch.zeros(2, 2))
    with pytest.raises(MotionDataError, match="does not broadcast"):
        forward_kinematics(torch.zeros(2, 22, 3, 3), torch.zeros(3, 3))
    with pytest.raises(MotionDataError, match="global_rotations"):
        global_to_local_rotations(torch.zeros(22, 4, 4))
    with pytest.raises(MotionDataError, match="rest_joints must have shape"):
        Skeleton.from_rest_joints(np.zeros((21, 3)))
    with pytest.raises(MotionDataError, match="NaN"):
        Skeleton.from_rest_joints(np.full((22, 3), np.nan))
    with pytest.raises(MotionDataError, match="parents"):
        Skeleton(torch.zeros(22, 3, dtype=torch.float64), parents=(-1, 2, *PARENTS[2:]))
