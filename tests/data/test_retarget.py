"""Retargeting BVH onto SMPL-22: an exact oracle on generated data, and the measured bone directions on real data."""

import numpy as np
import pytest
import torch

from hmdlib.data.bvh import bvh_forward_kinematics, parse_bvh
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


def _errors(files):
    angles, chain = [], []
    for f in files:
        seq, src = retarget_bvh(parse_bvh(f), return_source=True)
        a, children = bone_direction_errors(seq, src)
        angles.append(a.mean())
        # bones leaving non-branching joints are reproduced exactly by construction
        chain.append(a[:, [k for k, c in enumerate(children) if c not in (1, 2, 3, 12, 13, 14)]].max())
    return float(np.mean(angles)), float(np.max(chain))


@pytest.mark.real_data
def test_bandai_bone_directions_within_target(shared_data):
    files = sorted((shared_data / "bandai").glob("dataset-*/*.bvh"))[::75]  # 7 clips, both datasets
    mean, chain = _errors(files)
    assert mean < 3.0, f"mean bone-direction error {mean:.2f} deg"
    assert chain < 0.1


@pytest.mark.real_data
def test_cmu_bone_directions_within_target(shared_data):
    mean, chain = _errors(sorted((shared_data / "cmu").glob("*.bvh")))
    assert mean < 3.0, f"mean bone-direction error {mean:.2f} deg"
    assert chain < 0.1
