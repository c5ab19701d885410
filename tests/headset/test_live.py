"""LiveHeadset: a log pushed sample by sample gives the frames of the offline path; bad samples raise."""

from __future__ import annotations

import math

import pytest
import torch

from hmdlib.headset import Calibration, HeadsetInputError, LiveHeadset, headset_input


def _replay(live: LiveHeadset, log) -> list:
    frames = []
    for n in range(log.num_samples):
        frames += live.push(float(log.times[n]), log.positions[n], log.quaternions[n], log.valid[n])
    return frames + live.flush()


@pytest.mark.parametrize("calibrated", [False, True])
def test_live_equals_offline(unity_log, calibrated):
    log, _ = unity_log
    offline = headset_input(log)
    live = LiveHeadset("unity", calibration=offline.calibration if calibrated else None)
    frames = _replay(live, log)
    assert len(frames) == offline.num_frames
    assert torch.allclose(torch.tensor([f.time for f in frames], dtype=torch.float64), offline.times)
    assert torch.allclose(torch.stack([f.poses for f in frames]), offline.poses, atol=1e-9)
    assert torch.equal(torch.stack([f.valid for f in frames]), offline.valid)
    assert torch.equal(torch.stack([f.held for f in frames]), offline.held)
    c, o = live.calibration, offline.calibration  # estimated live from the same first 0.5 s
    assert (c.yaw, c.origin_x, c.origin_z, c.floor_height) == pytest.approx(
        (o.yaw, o.origin_x, o.origin_z, o.floor_height), abs=1e-12
    )


def test_a_hand_not_yet_tracked_takes_its_first_pose(unity_log):
    log, _ = unity_log
    valid = log.valid.clone()
    valid[:20, 2] = False  # the right controller comes on after 0.2 s
    late = type(log)(log.times, log.positions, log.quaternions, valid, log.convention, "late")
    offline = headset_input(late)
    frames = _replay(LiveHeadset("unity"), late)
    assert torch.allclose(torch.stack([f.poses for f in frames]), offline.poses, atol=1e-9)


def test_live_errors_leave_the_state():
    live = LiveHeadset("openxr", calibration=Calibration())
    p = torch.tensor([[0.0, 1.6, 0.0], [0.2, 1.0, -0.3], [-0.2, 1.0, -0.3]])
    q = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(3, 4)
    assert live.push(0.0, p, q) == []
    assert len(live.push(0.011, p, q)) == 1
    with pytest.raises(HeadsetInputError, match="before the previous sample"):
        live.push(0.005, p, q)
    with pytest.raises(HeadsetInputError, match="norm 2.000000"):
        live.push(0.02, p, 2 * q)
    with pytest.raises(HeadsetInputError, match=r"positions \[\.\.\., 3, 3\]"):
        live.push(0.02, p[:2], q)
    with pytest.raises(HeadsetInputError, match="time must be finite"):
        live.push(math.nan, p, q)
    frames = live.push(0.022, p, q) + live.push(0.034, p, q)  # the stream goes on
    assert [round(f.time, 4) for f in frames] == [0.0333]
    lost = torch.tensor([False, True, True])
    with pytest.raises(HeadsetInputError, match="the head is lost for 0.27 s"):
        for k in range(4, 60):
            live.push(k * 0.011, p, q, lost)


@pytest.mark.parametrize("calibrated", [False, True])
@pytest.mark.parametrize(
    "lost, named", [(0, "the head is never tracked"), (1, "the left hand is never tracked")]
)
def test_a_short_stream_without_a_tracker_raises_as_offline(unity_log, calibrated, lost, named):
    """0.1 s without the head (shorter than max_head_gap): flush returned no frames, where headset_input
    raises "the head is never tracked"; a hand never tracked raised a message naming no tracker."""
    log, _ = unity_log
    valid = log.valid[:10].clone()
    valid[:, lost] = False
    short = type(log)(
        log.times[:10], log.positions[:10], log.quaternions[:10], valid, log.convention, "short"
    )
    with pytest.raises(HeadsetInputError, match=named):
        headset_input(short)
    live = LiveHeadset("unity", calibration=Calibration() if calibrated else None)
    with pytest.raises(HeadsetInputError, match=f"LiveHeadset: {named}"):
        _replay(live, short)
    assert LiveHeadset("unity").flush() == []  # nothing pushed: nothing to flush
