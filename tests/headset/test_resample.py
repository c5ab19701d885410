"""Resampling timestamped tracker streams to 30 Hz on SE(3): exact on geodesic motion, validity carried,
repeated samples merged, bad timestamps and poses rejected."""

from __future__ import annotations

import math

import pytest
import torch

from hmdlib.geometry import se3, so3
from hmdlib.headset import HeadsetInputError, interpolate_stream, make_stream, resample_stream

F64 = torch.float64


def _geodesic(times: torch.Tensor) -> torch.Tensor:
    """Poses on a constant-velocity screw-free path: R(t) = exp(t w), p(t) = p0 + t v; [N, 1, 4, 4]."""
    w = torch.tensor([0.3, -1.1, 0.7], dtype=F64)
    v = torch.tensor([0.5, 0.1, -0.2], dtype=F64)
    R = so3.exp(times[:, None] * w)
    p = torch.tensor([0.1, 1.6, 0.0], dtype=F64) + times[:, None] * v
    return se3.from_rotation_translation(R, p)[:, None]


@pytest.mark.parametrize("rate", [72.0, 90.0, 120.0])
def test_resampling_is_exact_on_a_geodesic_with_jitter(rate):
    g = torch.Generator().manual_seed(int(rate))
    n = int(2 * rate)
    times = torch.arange(n, dtype=F64) / rate + 0.3 / rate * (torch.rand(n, generator=g, dtype=F64) - 0.5)
    times, _ = torch.sort(times)
    stream, repeats = make_stream(times, _geodesic(times))
    assert repeats == 0
    t, poses, valid = resample_stream(stream, 30.0)
    assert torch.allclose(t[1:] - t[:-1], torch.full_like(t[1:], 1 / 30))
    assert t[-1] <= times[-1] and valid.all()
    assert torch.allclose(poses, _geodesic(t), atol=1e-10)


def test_validity_follows_the_neighbours():
    times = torch.arange(10, dtype=F64) / 90
    valid = torch.ones(10, 2, dtype=torch.bool)
    valid[4, 0] = False  # one lost sample of tracker 0
    poses = torch.cat([_geodesic(times)] * 2, 1)
    poses[4, 0] = float("nan")  # its values are never read
    stream, _ = make_stream(times, poses, valid)
    q = torch.tensor([3.5 / 90, 4.0 / 90, 4.5 / 90, 5.0 / 90, 6.2 / 90, -0.01, 0.2])
    out, ok = interpolate_stream(stream, q)
    assert ok[:, 0].tolist() == [False, False, False, True, True, False, False]
    assert ok[:, 1].tolist() == [True, True, True, True, True, False, False]
    assert torch.isfinite(out).all()


def test_gaps_longer_than_max_gap_are_not_interpolated():
    times = torch.tensor([0.0, 0.011, 0.3, 0.311], dtype=F64)  # a hole of 0.29 s: missing samples
    stream, _ = make_stream(times, _geodesic(times))
    _, ok = interpolate_stream(stream, torch.tensor([0.005, 0.1, 0.305]), max_gap=0.1)
    assert ok[:, 0].tolist() == [True, False, True]
    _, ok = interpolate_stream(stream, torch.tensor([0.1]), max_gap=0.5)
    assert ok.all()


def test_repeated_samples_are_merged_keeping_the_last():
    times = torch.tensor([0.0, 0.011, 0.011, 0.022], dtype=F64)
    poses = _geodesic(times).clone()
    poses[1, 0, 0, 3] = 99.0  # the first copy differs: the later one is kept
    stream, repeats = make_stream(times, poses)
    assert repeats == 1 and stream.num_samples == 3
    assert stream.poses[1, 0, 0, 3] != 99.0


def test_bad_streams_are_named():
    times = torch.tensor([0.0, 0.02, 0.01], dtype=F64)
    with pytest.raises(HeadsetInputError, match="timestamps go backwards at sample 2"):
        make_stream(times, _geodesic(times))
    with pytest.raises(HeadsetInputError, match=r"poses must have shape \[3, K, 4, 4\]"):
        make_stream(torch.zeros(3), torch.zeros(3, 4, 4))
    ok_times = torch.tensor([0.0, 0.01, 0.02], dtype=F64)
    poses = _geodesic(ok_times).clone()
    poses[1, 0, 0, 0] = math.nan
    with pytest.raises(HeadsetInputError, match="sample 1 .* NaN or inf in a valid pose"):
        make_stream(ok_times, poses)
    poses = _geodesic(ok_times).clone()
    poses[2, 0, :3, :3] *= 1.1
    with pytest.raises(HeadsetInputError, match="sample 2 .* not a rigid motion"):
        make_stream(ok_times, poses)
    with pytest.raises(HeadsetInputError, match="NaN or inf in the timestamps"):
        make_stream(torch.tensor([0.0, math.nan, 0.02]), _geodesic(ok_times))


def test_a_frame_on_a_sample_is_on_it_from_either_side_of_rounding():
    """Device timestamps with an epoch (here 12345.678 s) minus the first one put a 30 Hz frame that falls
    on a 90 Hz sample 1e-13 s before or after it, by rounding: either way the frame is on that sample, so a
    tracker that comes back at that sample is valid there (it was valid or not by the rounding's sign)."""
    times = 12345.678 + torch.arange(120, dtype=F64) / 90
    times = times - times[0]
    frames = torch.arange(40, dtype=F64) / 30
    assert (frames - times[::3] < 0).any() and (frames - times[::3] > 0).any()  # rounding both ways
    poses = _geodesic(times)
    for k in range(30, 66, 3):  # lost up to sample k - 1, back at sample k, on which frame k / 3 falls
        valid = torch.ones(120, 1, dtype=torch.bool)
        valid[:k] = False
        stream, _ = make_stream(times, poses, valid)
        t, out, ok = resample_stream(stream, 30.0)
        assert ok[k // 3 :, 0].all() and not ok[: k // 3, 0].any(), k
        assert torch.allclose(out[k // 3], poses[k], atol=1e-9)
