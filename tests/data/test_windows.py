"""MotionWindows / WindowBatch: gathered batches equal explicitly materialised windows."""

import numpy as np
import pytest
import torch

from hmdlib.data.preprocess import num_windows
from hmdlib.data.windows import MotionWindows, WindowBatch
from hmdlib.errors import ConfigError
from hmdlib.geometry import se3
from hmdlib.skeleton import HEAD_AND_HANDS, PELVIS, forward_kinematics
from tests.data._toy_motion import toy_dataset

LENGTHS = [64, 65, 67, 68, 150]


@pytest.fixture(scope="module")
def sequences():
    return toy_dataset(LENGTHS, seed=11)


@pytest.fixture(scope="module", params=["pelvis", "headset"])
def windows(request, sequences):
    return MotionWindows.from_sequences(sequences, length=16, stride=4, frame=request.param)


def test_frames_stored_once(windows, sequences):
    assert windows.num_frames == sum(LENGTHS)  # not windows x L
    assert len(windows) == sum(num_windows(T, 16, 4) for T in LENGTHS)
    assert windows.global_poses.shape == (sum(LENGTHS), 22, 4, 4)
    assert windows.canonical.shape == (len(windows), 4, 4)


def test_batch_equals_materialised_windows(windows, sequences):
    idx = torch.tensor([0, 5, len(windows) - 1, 17])
    batch = windows.batch(idx)
    assert isinstance(batch, WindowBatch) and len(batch) == 4 and batch.length == 16
    for b, w in enumerate(idx.tolist()):
        info = windows.window_info(w)
        seq = sequences[windows.sequence_names.index(info["sequence"])]
        world = seq.global_poses()[info["start"] : info["start"] + 16]
        # the same window, materialised: world poses slice, then the window's canonical transform
        expected = batch.canonical[b] @ world
        torch.testing.assert_close(batch.global_poses[b], expected, atol=1e-5, rtol=0)
        torch.testing.assert_close(batch.world_poses()[b], world, atol=1e-5, rtol=0)
        # parent-relative rotations unchanged, root rotation = canonical pelvis rotation
        local = seq.local_rotations[info["start"] : info["start"] + 16]
        torch.testing.assert_close(batch.local_rotations[b, :, 1:], local[:, 1:])
        torch.testing.assert_close(batch.local_rotations[b, :, 0], batch.global_poses[b, :, PELVIS, :3, :3])
        np.testing.assert_array_equal(batch.factors["frame_index"][b].numpy(), info["start"] + np.arange(16))


def test_local_rotations_reproduce_global_poses(windows):
    batch = windows.batch(torch.arange(len(windows)))
    fk = forward_kinematics(batch.local_rotations, batch.global_poses[..., PELVIS, :3, 3])
    torch.testing.assert_close(fk, batch.global_poses, atol=2e-5, rtol=0)


def test_final_frame_is_canonical(windows):
    batch = windows.batch(torch.arange(len(windows)))
    joint = PELVIS if windows.frame == "pelvis" else 15
    final = batch.global_poses[:, -1, joint]
    assert final[:, [0, 2], 3].abs().max() < 1e-5
    assert final[:, 0, 2].abs().max() < 1e-5 and (final[:, 2, 2] > 0).all()


def test_features(windows):
    batch = windows.batch([1, 2, 3])
    hh, body = batch.head_and_hands_features(), batch.body_features()
    assert hh.shape == (3, 16, 3, 12) and body.shape == (3, 16, 22, 12)
    assert body.flatten(-2).shape[-1] == 264 and hh.flatten(-2).shape[-1] == 36
    torch.testing.assert_close(hh, body[:, :, list(HEAD_AND_HANDS)])
    torch.testing.assert_close(se3.from_features(body), batch.global_poses)


def test_iterate_covers_every_window_once(windows):
    n = len(windows)
    seen = torch.cat(
        [b.window_index for b in windows.iterate(7, shuffle=True, generator=torch.Generator().manual_seed(1))]
    )
    assert sorted(seen.tolist()) == list(range(n))
    again = torch.cat(
        [b.window_index for b in windows.iterate(7, shuffle=True, generator=torch.Generator().manual_seed(1))]
    )
    assert torch.equal(seen, again) and not torch.equal(seen, torch.arange(n))
    ordered = torch.cat([b.window_index for b in windows.iterate(7)])
    assert torch.equal(ordered, torch.arange(n))
    sizes = [len(b) for b in windows.iterate(7, drop_last=True)]
    assert set(sizes) == {7} and len(sizes) == n // 7 == windows.num_batches(7, drop_last=True)
    assert windows.num_batches(7) == -(-n // 7)
    with pytest.raises(ConfigError, match="batch_size"):
        next(windows.iterate(0))


def test_index_errors_and_subset(windows):
    with pytest.raises(IndexError):
        windows.batch([len(windows)])
    sub = windows.subset([3, 4])
    assert len(sub) == 2 and sub.global_poses is windows.global_poses
    torch.testing.assert_close(sub.batch([0, 1]).global_poses, windows.batch([3, 4]).global_poses)


def test_state_dict_round_trip(windows):
    restored = MotionWindows.from_state_dict(windows.state_dict())
    assert (restored.length, restored.stride, restored.frame, restored.sequence_names) == (
        windows.length,
        windows.stride,
        windows.frame,
        windows.sequence_names,
    )
    a, b = windows.batch(torch.arange(len(windows))), restored.batch(torch.arange(len(windows)))
    assert torch.equal(a.global_poses, b.global_poses) and torch.equal(a.local_rotations, b.local_rotations)
    assert a.factors.keys() == b.factors.keys() and all(
        torch.equal(a.factors[k], b.factors[k]) for k in a.factors
    )


def test_short_sequences_give_frames_but_no_windows():
    w = MotionWindows.from_sequences(toy_dataset([10, 40]), length=16)
    assert w.num_frames == 50 and len(w) == num_windows(40, 16)
    empty = MotionWindows.from_sequences([], length=16)
    assert len(empty) == 0 and list(empty.iterate(4)) == []
