"""Retargeting BVH onto SMPL-22: an exact oracle on generated data, and the measured bone directions on real data."""

import numpy as np
import pytest
import torch

from hmdlib.data.amass import load_amass_npz
from hmdlib.data.bvh import bvh_forward_kinematics, load_bvh, parse_bvh
from hmdlib.data.retarget import (
    SKELETON_MAPS,
    SkeletonMap,
    bone_direction_errors,
    calibrate,
    detect_skeleton_map,
    retarget_bvh,
)
from hmdlib.geometry import so3
from hmdlib.skeleton import HEAD_AND_HANDS, JOINT_NAMES, Skeleton, forward_kinematics
from tests.data._bvh_synth import smpl_bvh

SMPL_IDENTITY_MAP = SkeletonMap(
    name="smpl",
    rotation_source=JOINT_NAMES,
    position_source=tuple((n,) for n in JOINT_NAMES),
    scale=0.01,
    dataset="test",
    licence="test",
)


def _source_rotations(data, smap):
    R, _ = bvh_forward_kinematics(data, smap.scale)
    return R[:, [data.skeleton.index(n) for n in smap.rotation_source]]


def test_retargeting_the_smpl_skeleton_onto_itself_is_exact(tmp_path):
    # oracle: a BVH of SMPL in its T-pose rest must come back with the same local rotations and root
    path, local, root = smpl_bvh(tmp_path / "smpl.bvh", num_frames=12, seed=3)
    seq = retarget_bvh(parse_bvh(path), SMPL_IDENTITY_MAP)
    np.testing.assert_allclose(seq.local_rotations.numpy(), local, atol=1e-5)
    np.testing.assert_allclose(seq.root_position.numpy(), root, atol=1e-5)


def test_exact_under_a_world_rotation_of_the_source(tmp_path):
    # rotating the source root by a heading rotates the output root orientation the same way
    path, local, root = smpl_bvh(tmp_path / "smpl.bvh", num_frames=5, seed=4)
    seq = retarget_bvh(parse_bvh(path), SMPL_IDENTITY_MAP)
    poses = forward_kinematics(torch.from_numpy(local), torch.from_numpy(root), Skeleton.smpl_mean())
    np.testing.assert_allclose(seq.global_poses().double().numpy(), poses.numpy(), atol=1e-5)


@pytest.mark.real_data
@pytest.mark.parametrize(
    "rel", ["bandai/dataset-1/dataset-1_kick_normal_001.bvh", "cmu/02_01.bvh", "cmu/131_01.bvh"]
)
def test_head_and_wrists_follow_the_source_up_to_a_constant(shared_data, rel):
    data = parse_bvh(shared_data / rel)
    smap = detect_skeleton_map(data)
    seq = retarget_bvh(data, smap)
    S = _source_rotations(data, smap)[:, list(HEAD_AND_HANDS)]
    G = seq.global_poses()[:, list(HEAD_AND_HANDS), :3, :3].double()
    rel_rot = torch.from_numpy(S).transpose(-1, -2) @ G  # must be the same for every frame
    spread = so3.geodesic_angle(rel_rot[:1], rel_rot)
    assert float(spread.max()) < np.radians(0.05)


@pytest.mark.real_data
def test_calibration_is_per_skeleton_not_per_clip(shared_data):
    a = parse_bvh(shared_data / "bandai/dataset-1/dataset-1_walk_active_001.bvh")
    b = parse_bvh(shared_data / "bandai/dataset-2/dataset-2_wave-both-hands_active_003.bvh")
    Ca, _ = calibrate(a, SKELETON_MAPS["bandai"], Skeleton.smpl_mean())
    Cb, _ = calibrate(b, SKELETON_MAPS["bandai"], Skeleton.smpl_mean())
    angle = so3.geodesic_angle(torch.from_numpy(Ca), torch.from_numpy(Cb))
    assert float(angle.max()) < np.radians(1.0)


@pytest.mark.real_data
@pytest.mark.parametrize(
    "rel, expected",
    [
        ("bandai/dataset-1/dataset-1_bow_active_001.bvh", "bandai"),
        ("cmu/02_01.bvh", "cmu"),
        ("cmu/131_01.bvh", "cmu_3dsmax"),
    ],
)
def test_detect_skeleton_map(shared_data, rel, expected):
    assert detect_skeleton_map(parse_bvh(shared_data / rel)).name == expected


LIMB_BONES = (4, 5, 7, 8, 10, 11, 18, 19, 20, 21)  # children of the aligned joints: exact by construction
FOLLOW_CHAIN = (
    *LIMB_BONES,
    6,
    9,
    15,
    16,
    17,
)  # with torso="follow": every bone leaving a non-branching joint


def _errors(files, torso="natural"):
    angles, exact = [], []
    for f in files:
        seq, src = retarget_bvh(parse_bvh(f), return_source=True, torso=torso)
        a, children = bone_direction_errors(seq, src)
        angles.append(a.mean())
        chain = LIMB_BONES if torso == "natural" else FOLLOW_CHAIN
        exact.append(a[:, [k for k, c in enumerate(children) if c in chain]].max())
    return float(np.mean(angles)), float(np.max(exact))


# torso="natural" (default) keeps SMPL's spine, neck and collar shape: its torso bones differ from the rig's
# by a constant (Bandai 8.3 deg mean over all bones, CMU 6-7.4, docs/real_data.md); "follow" lays every
# chain bone on the rig's (1.3 deg, as before the fix) at the price of 40-60 deg spine3 and neck rotations.
@pytest.mark.real_data
@pytest.mark.parametrize("torso, bound", [("natural", 10.0), ("follow", 3.0)])
def test_bandai_bone_directions_within_target(shared_data, torso, bound):
    files = sorted((shared_data / "bandai").glob("dataset-*/*.bvh"))[::75]  # 7 clips, both datasets
    mean, exact = _errors(files, torso)
    assert mean < bound, f"mean bone-direction error {mean:.2f} deg"
    assert exact < 0.1


@pytest.mark.real_data
@pytest.mark.parametrize("torso, bound", [("natural", 10.0), ("follow", 3.0)])
def test_cmu_bone_directions_within_target(shared_data, torso, bound):
    mean, exact = _errors(sorted((shared_data / "cmu").glob("*.bvh")), torso)
    assert mean < bound, f"mean bone-direction error {mean:.2f} deg"
    assert exact < 0.1


def _swing_twist(local: torch.Tensor, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swing and twist angles (deg) of local rotations [..., 3, 3] about the rest bone ``axis`` [3]."""
    axis = axis / np.linalg.norm(axis)
    q = so3.matrix_to_quaternion(local.double()).numpy()  # (x, y, z, w)
    twist = 2 * np.arctan2(np.abs(q[..., :3] @ axis), np.abs(q[..., 3]))
    swing = np.arccos(np.clip((local.double().numpy() @ axis) @ axis, -1.0, 1.0))
    return np.degrees(swing), np.degrees(twist)


TORSO = [JOINT_NAMES.index(n) for n in ("spine1", "spine2", "spine3", "neck", "head")]
NEUTRAL_FRAMES = [  # first frames in which the actor stands, arms hanging
    "bandai/dataset-2/dataset-2_walk_normal_001.bvh",
    "bandai/dataset-2/dataset-2_raise-up-both-hands_normal_001.bvh",
    "bandai/dataset-2/dataset-2_wave-left-hand_normal_003.bvh",
    "cmu/02_01.bvh",
]


@pytest.mark.real_data
@pytest.mark.parametrize("rel", NEUTRAL_FRAMES)
def test_neutral_standing_frame_gives_a_natural_smpl_pose(shared_data, rel):
    # tolerances: a standing SMPL body has spine/neck/head/collar rotations of a few degrees, shoulders
    # abducted 60-90 deg down from the T-pose with little humeral twist (Bandai 5-10 deg; CMU 02_01 starts
    # mid-stride, right arm 31 deg), nearly straight knees
    seq = load_bvh(shared_data / rel)
    local = seq.local_rotations[0]
    angle = np.degrees(so3.geodesic_angle(local.double()).numpy())
    assert angle[TORSO].max() < 20.0, angle[TORSO].round(1)
    assert angle[[13, 14]].max() < 20.0
    assert angle[[4, 5]].max() < 25.0
    rest = Skeleton.smpl_mean().rest_joints.double().numpy()
    for sh, el in ((16, 18), (17, 19)):
        swing, twist = _swing_twist(local[sh], rest[el] - rest[sh])
        assert 60.0 < swing < 100.0 and twist < 35.0, (JOINT_NAMES[sh], swing, twist)


@pytest.mark.real_data
@pytest.mark.parametrize("pattern", ["bandai/dataset-2/dataset-2_walk_*_001.bvh", "cmu/02_01.bvh"])
def test_walking_torso_rotations_match_amass(shared_data, pattern):
    # AMASS holds true SMPL poses: the per-joint median local angle of spine, neck and head in walking must
    # not exceed AMASS's by more than 12 deg (the old exact-bone retargeting gave 40-60 deg at spine3 and neck)
    amass = torch.cat(
        [load_amass_npz(f).local_rotations for f in sorted((shared_data / "amass").glob("*.npz"))]
    )
    walk = torch.cat([load_bvh(f).local_rotations for f in sorted(shared_data.glob(pattern))])
    med = {
        k: np.degrees(np.median(so3.geodesic_angle(v.double()).numpy(), 0))
        for k, v in (("a", amass), ("w", walk))
    }
    assert (med["w"][TORSO] - med["a"][TORSO]).max() < 12.0, (med["w"][TORSO], med["a"][TORSO])
    rest = Skeleton.smpl_mean().rest_joints.double().numpy()
    for j, child in zip(TORSO[:-1], (6, 9, 12, 15), strict=True):  # twist about each spine/neck bone
        _, twist = _swing_twist(walk[:, j], rest[child] - rest[j])
        assert np.median(twist) < 10.0 and np.percentile(twist, 95) < 30.0, (JOINT_NAMES[j], twist.mean())


@pytest.mark.real_data
def test_follow_mode_reproduces_the_rig_bones_with_bent_spines(shared_data):
    data = parse_bvh(shared_data / "bandai/dataset-2/dataset-2_walk_normal_001.bvh")
    natural, follow = (retarget_bvh(data, torso=t).local_rotations.double() for t in ("natural", "follow"))
    spine3_neck = [JOINT_NAMES.index("spine3"), JOINT_NAMES.index("neck")]
    med = lambda L: np.degrees(np.median(so3.geodesic_angle(L[:, spine3_neck]).numpy(), 0))  # noqa: E731
    assert med(follow).min() > 25.0 and med(natural).max() < 15.0


@pytest.mark.real_data
@pytest.mark.parametrize("side, up, down", [("left", 20, 21), ("right", 21, 20)])
def test_raising_one_hand_raises_that_smpl_wrist(shared_data, side, up, down):
    # the body's left is +X in SMPL's frame and joint 20 its left wrist: the actor's raised hand must be it
    seq = load_bvh(shared_data / f"bandai/dataset-2/dataset-2_raise-up-{side}-hand_normal_001.bvh")
    J = seq.joint_positions().double().numpy()
    head = np.median(J[:, 15, 1])
    assert J[:, up, 1].max() > head + 0.05 and J[:, down, 1].max() < head - 0.4
    # and the pose is not a mirror image: walking, the left hip is on the walker's left (up x forward)
    walk = load_bvh(shared_data / "bandai/dataset-2/dataset-2_walk_normal_001.bvh").joint_positions().double()
    forward = (walk[-1, 0] - walk[0, 0]).numpy() * [1, 0, 1]
    left = np.cross([0.0, 1.0, 0.0], forward / np.linalg.norm(forward))
    assert float(np.median((walk[:, 1] - walk[:, 2]).numpy() @ left)) > 0.1
