"""Training-data augmentation (hmdlib.data.augment): each lever's geometry, its place in the pipeline (training
clips only), and bad levers."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hmdlib.data.augment import (
    MIRROR_PERMUTATION,
    augment,
    change_speed,
    check_levers,
    copy_levers,
    mirror,
    mixed_in,
    offset_height,
)
from hmdlib.data.datasets import prepare_sequences
from hmdlib.errors import ConfigError
from hmdlib.skeleton import JOINT_NAMES, Skeleton
from hmdlib.training import RunConfig
from tests.data._toy_motion import toy_dataset, toy_sequence

M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))


def _clip(num_frames=90, seed=0):
    return dataclasses.replace(toy_sequence(num_frames, seed=seed), factors={})


def _symmetric(sequence):
    """The sequence on a left-right symmetric skeleton (the mean skeleton's left side mirrored to the right)."""
    rest = Skeleton.smpl_mean().rest_joints.clone()
    rest[:, 0] = rest[:, 0] - rest[0, 0]  # the pelvis on the plane of symmetry
    for j, k in enumerate(MIRROR_PERMUTATION):
        if k > j:  # left joint j (odd pairs start left): its right partner is the mirror image
            rest[k] = rest[j] * torch.tensor([-1.0, 1.0, 1.0], dtype=rest.dtype)
        elif k == j:
            rest[j, 0] = 0.0
    return dataclasses.replace(sequence, skeleton=Skeleton(rest))


def test_the_mirror_permutation_swaps_left_and_right_names():
    for j, k in enumerate(MIRROR_PERMUTATION):
        swapped = JOINT_NAMES[j].replace("left", "#").replace("right", "left").replace("#", "right")
        assert JOINT_NAMES[k] == swapped
    assert sorted(MIRROR_PERMUTATION) == list(range(22))


def test_mirror_is_the_reflection_of_the_body_on_a_symmetric_skeleton():
    clip = _symmetric(_clip())
    poses, mirrored = clip.global_poses().double(), mirror(clip).global_poses().double()
    perm = list(MIRROR_PERMUTATION)
    expected_positions = poses[:, perm, :3, 3] @ M
    expected_rotations = M @ poses[:, perm, :3, :3] @ M
    assert torch.allclose(mirrored[..., :3, 3], expected_positions, atol=1e-5)
    assert torch.allclose(mirrored[..., :3, :3], expected_rotations, atol=1e-5)
    det = torch.linalg.det(mirror(clip).local_rotations.double())
    assert torch.allclose(det, torch.ones_like(det), atol=1e-5)  # proper rotations, not reflections


def test_mirror_on_the_mean_skeleton_is_within_its_asymmetry_and_twice_is_the_identity():
    clip = _clip()
    perm = list(MIRROR_PERMUTATION)
    offsets = Skeleton.smpl_mean().offsets.double()
    asymmetry = float((offsets - offsets[perm] @ M).norm(dim=-1).max())  # 1.1 cm per bone
    error = (mirror(clip).joint_positions().double() - clip.joint_positions().double()[:, perm] @ M).norm(
        dim=-1
    )
    assert 0 < float(error.max()) < 6 * asymmetry  # up to six bones from the pelvis to a wrist
    twice = mirror(mirror(clip))
    assert torch.allclose(twice.local_rotations, clip.local_rotations, atol=1e-6)
    assert torch.allclose(twice.root_position, clip.root_position)
    assert mirror(clip).name == "toy~mirror" and mirror(clip).fps == clip.fps


def test_a_left_hand_raise_becomes_a_right_hand_raise():
    clip = _clip()
    left, right = JOINT_NAMES.index("left_wrist"), JOINT_NAMES.index("right_wrist")
    raised = clip.local_rotations.clone()
    shoulder = JOINT_NAMES.index("left_shoulder")
    angle = torch.tensor(1.2)
    raised[:, shoulder] = torch.tensor(
        [[torch.cos(angle), -torch.sin(angle), 0], [torch.sin(angle), torch.cos(angle), 0], [0, 0, 1]]
    )
    clip = dataclasses.replace(clip, local_rotations=raised)
    p, q = clip.joint_positions(), mirror(clip).joint_positions()
    height = lambda x, j: x[:, j, 1] - x[:, 0, 1]  # noqa: E731
    assert torch.allclose(height(q, right), height(p, left), atol=0.03)
    assert torch.allclose(height(q, left), height(p, right), atol=0.03)
    assert not torch.allclose(height(p, left), height(p, right), atol=0.03)  # the test means something


def test_speed_plays_the_motion_faster_at_the_same_frame_rate():
    clip = _clip(121)
    fast, slow = change_speed(clip, 2.0), change_speed(clip, 0.5)
    assert fast.fps == slow.fps == clip.fps
    assert fast.num_frames == 61 and slow.num_frames == 241
    assert torch.allclose(fast.root_position, clip.root_position[::2], atol=1e-6)  # frame n = source frame 2n
    assert torch.allclose(slow.root_position[::2], clip.root_position, atol=1e-6)
    assert torch.allclose(slow.local_rotations[::2], clip.local_rotations, atol=1e-5)
    assert fast.name == "toy~speed:2"


def test_height_moves_the_whole_body():
    clip = _clip()
    up = offset_height(clip, 0.05)
    delta = up.joint_positions() - clip.joint_positions()
    assert torch.allclose(delta, torch.tensor([0.0, 0.05, 0.0]).expand_as(delta), atol=1e-6)


def test_prepare_sequences_augments_the_training_clips_only():
    clips = [dataclasses.replace(s, factors={}) for s in toy_dataset([100 + 5 * i for i in range(40)])]
    plain = prepare_sequences(clips)
    augmented = prepare_sequences(clips, augment=["mirror", "speed:1.25"])
    assert len(augmented.test) == len(plain.test) and len(augmented.validation) == len(plain.validation)
    for split in ("test", "validation"):
        assert torch.equal(augmented.split(split).global_poses, plain.split(split).global_poses)
    train_names = set(plain.train.sequence_names)
    assert set(augmented.train.sequence_names) == train_names | {
        f"{n}~{lever}" for n in train_names for lever in ("mirror", "speed:1.25")
    }
    mirrored = [n for n in augmented.train.sequence_names if n.endswith("~mirror")]
    assert len(mirrored) == len(train_names)
    assert not set(plain.test.sequence_names) & {n.split("~")[0] for n in augmented.train.sequence_names}
    assert augmented.manifest["augment"] == {
        "levers": ["mirror", "speed:1.25"],
        "train_clips_added": 2 * len(train_names),
    }
    assert "augment" not in plain.manifest and augmented.manifest_hash != plain.manifest_hash
    assert prepare_sequences(clips).manifest_hash == plain.manifest_hash


@pytest.mark.parametrize(
    "levers, message",
    [
        (["twist"], "unknown lever 'twist'"),
        (["speed:fast"], "'fast' is not a number"),
        (["speed:3"], "speed must be within 0.5..2"),
        (["speed"], "unknown lever 'speed'"),
        (["height:1"], r"height offset must be within \+-0.3"),
        (["mirror", "mirror"], "levers repeated: mirror"),
        ("mirror", "give a list of levers"),
        ([3], "levers are strings"),
    ],
)
def test_bad_levers_are_named(levers, message):
    with pytest.raises(ConfigError, match=message):
        check_levers(levers)


def test_clips_with_factors_are_not_augmented_and_configs_check_their_levers():
    with pytest.raises(ConfigError, match="latent factors"):
        augment([toy_sequence(80)], ["mirror"])
    assert augment([toy_sequence(80)], []) == []
    config = RunConfig(name="a", setting=1, data_source="real", data_paths=("bandai",), augment=("mirror",))
    assert RunConfig.from_dict(config.to_dict()) == config
    assert config.identity_hash() != config.replace(augment=()).identity_hash()
    assert "augment" not in config.replace(augment=()).identity_values()  # unaugmented runs keep their hash
    with pytest.raises(ConfigError, match="field 'augment'.*unknown lever 'flip'"):
        config.replace(augment=("flip",))
    with pytest.raises(ConfigError, match="field 'augment'.*synthetic"):
        RunConfig(name="b", setting=1, augment=("mirror",))


@pytest.mark.real_data
def test_prepare_real_augments_bvh_training_clips_and_caches_them_apart(shared_data, tmp_path):
    from hmdlib.data import prepare_real

    clips = sorted((shared_data / "bandai" / "dataset-1").glob("dataset-1_walk*.bvh"))[:12]
    if len(clips) < 4:
        pytest.skip(f"too few Bandai walk clips in {shared_data / 'bandai'}")
    plain = prepare_real(clips, cache_dir=tmp_path)
    mirrored = prepare_real(clips, cache_dir=tmp_path, augment=["mirror"])
    assert not mirrored.from_cache and mirrored.manifest_hash != plain.manifest_hash
    assert len(mirrored.train) == 2 * len(plain.train) and len(mirrored.test) == len(plain.test)
    assert torch.equal(mirrored.test.global_poses, plain.test.global_poses)
    assert prepare_real(clips, cache_dir=tmp_path, augment=["mirror"]).from_cache
    assert prepare_real(clips, cache_dir=tmp_path).manifest_hash == plain.manifest_hash


def test_synthetic_minutes_are_mixed_into_training_only_without_factors():
    clips = [dataclasses.replace(s, factors={}) for s in toy_dataset([100 + 5 * i for i in range(40)])]
    plain = prepare_sequences(clips)
    mixed = prepare_sequences(clips, augment=["mirror", "synthetic:1"])
    for split in ("test", "validation"):
        assert torch.equal(mixed.split(split).global_poses, plain.split(split).global_poses)
    added = [n for n in mixed.train.sequence_names if n.endswith("~synthetic:1")]
    assert added and all(n.startswith("synthetic_0_") for n in added)
    assert {mixed.train.sequence_datasets[mixed.train.sequence_names.index(n)] for n in added} == {
        "synthetic"
    }
    frames = sum(s.num_frames for s in mixed_in(["synthetic:1"]))
    assert abs(frames / 30.0 - 60.0) < 1.0  # one minute at 30 Hz
    assert all(not s.factors for s in mixed_in(["synthetic:1"]))
    train_names = set(plain.train.sequence_names)
    assert mixed.manifest["augment"]["train_clips_added"] == len(train_names) + len(added)
    assert copy_levers(["mirror", "synthetic:1", "speed:0.8"]) == ("mirror", "speed:0.8")
    assert augment(clips[:2], ["synthetic:1"]) == []  # it copies nothing


@pytest.mark.parametrize(
    "lever, message",
    [
        ("synthetic:0", "synthetic minutes must be within"),
        ("synthetic:500", "within 0..240"),
        ("synthetic:x", "'x' is not a number"),
    ],
)
def test_bad_synthetic_minutes_are_named(lever, message):
    with pytest.raises(ConfigError, match=message):
        check_levers([lever])
