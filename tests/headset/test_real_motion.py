"""A device log made from real motion capture (Bandai Namco, a left hand raised), through the pipeline:
the motion comes back, and the raised hand is the SMPL left wrist. Skips without ../shared/data."""

from __future__ import annotations

import pytest
import torch

from hmdlib.data import load_source
from hmdlib.data.preprocess import canonical_transform_from_reference
from hmdlib.headset import device_log_from_motion, headset_input
from hmdlib.skeleton import HEAD_AND_HANDS

CLIP = "bandai/dataset-2/dataset-2_raise-up-left-hand_normal_002.bvh"


@pytest.mark.real_data
def test_a_real_clip_as_an_openxr_device(shared_data):
    path = shared_data / CLIP
    if not path.is_file():
        pytest.skip(f"{path} not found")
    sequence = load_source(path, dataset="bandai", target_fps=None, min_frames=None)  # its own rate (30 Hz)
    log = device_log_from_motion(sequence, "openxr", rate=90.0, dropouts=(("right", 1.0, 1.5),), seed=0)
    frames = headset_input(log)
    truth = sequence.global_poses().double()[:, list(HEAD_AND_HANDS)]
    # truth at the frames' times (multiples of 1/30 s from the first sample: the clip's own frames)
    idx = torch.round(frames.times * sequence.fps).long().clamp(max=truth.shape[0] - 1)
    truth = truth[idx]
    a = canonical_transform_from_reference(frames.poses[0, 0]) @ frames.poses
    b = canonical_transform_from_reference(truth[0, 0]) @ truth
    err = (a[..., :3, 3] - b[..., :3, 3]).norm(dim=-1)[frames.valid]
    assert err.max() < 0.005 and err.mean() < 0.001  # m (measured 1.5 mm and 0.16 mm)
    # the raised hand is the left one: joint 20 (input slot 1) well above joint 21 at its highest
    top = int(torch.argmax(frames.poses[:, 1, 1, 3]))
    assert frames.poses[top, 1, 1, 3] > frames.poses[top, 2, 1, 3] + 0.3
    assert frames.poses[top, 1, 1, 3] > frames.poses[top, 0, 1, 3]  # above the head
