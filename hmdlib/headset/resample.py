"""Timestamped tracker streams and their resampling to the model's 30 Hz on SE(3).

A device delivers samples at its own rate (72, 90, 120 Hz), with timing jitter, now and then a sample twice
or none at all, and a validity flag per tracker. :class:`TrackedStream` holds such a stream (any
convention, any rate); :func:`interpolate_stream` evaluates it at given times and :func:`resample_stream`
at ``t0 + k / fps``:

* rotation by slerp between the two samples around ``t``, ``R(t) = R_i exp(w log(R_i^T R_j))``,
  ``w = (t - t_i) / (t_j - t_i)`` (the geodesic; :mod:`hmdlib.geometry.so3`), position linearly:
  the same rule as :func:`hmdlib.data.datasets.resample` for motion capture;
* validity: a resampled tracker is valid when both of its interpolation neighbours are valid (only the
  one sample when ``t`` falls on it, within :data:`TIME_TOLERANCE` on either side) and they are at most
  ``max_gap`` seconds apart (interpolating over a longer hole in the stream would invent motion); times
  outside the stream are invalid;
* repeated samples (the same timestamp twice) are merged, the later one kept; timestamps that go
  backwards are an error (:class:`~hmdlib.headset.errors.HeadsetInputError` naming the sample).

Values of invalid samples are never read (they may be NaN, zeros or stale).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hmdlib.geometry import so3
from hmdlib.headset.errors import HeadsetInputError

Tensor = torch.Tensor

__all__ = [
    "TrackedStream",
    "make_stream",
    "interpolate_stream",
    "resample_stream",
    "MAX_GAP",
    "ROTATION_TOLERANCE",
    "TIME_TOLERANCE",
]

MAX_GAP = 0.1
"""Seconds: the longest interval between two valid samples that is interpolated (9 frames at 90 Hz)."""

TIME_TOLERANCE = 1e-9
"""Seconds: a query time this close to a sample's time is on that sample (one nanosecond, XrTime's unit)."""

ROTATION_TOLERANCE = 1e-3
"""A valid pose's rotation block ``R`` must satisfy ``|R^T R - I| <= `` this entrywise, and ``det R > 0``."""


@dataclass(frozen=True)
class TrackedStream:
    """Samples of K trackers (head, left, right: K = 3) at increasing times.

    times: [N] float64 seconds, strictly increasing; poses: [N, K, 4, 4] float64 (identity where invalid);
    valid: [N, K] bool. Build it with :func:`make_stream`, which checks and cleans its input.
    """

    times: Tensor
    poses: Tensor
    valid: Tensor

    @property
    def num_samples(self) -> int:
        return int(self.times.shape[0])


def make_stream(times, poses, valid=None, what: str = "stream") -> tuple[TrackedStream, int]:
    """Check and clean a timestamped stream -> ``(stream, number of repeated samples merged)``.

    times: [N] seconds (non-decreasing: equal times are repeated samples, the later kept); poses:
    [N, K, 4, 4]; valid: [N, K] bool (default: all True). Valid poses must be finite rigid motions
    (:data:`ROTATION_TOLERANCE`); invalid ones are replaced by the identity. Raises
    :class:`~hmdlib.headset.errors.HeadsetInputError` naming ``what``, the sample and the tracker.
    """
    times = torch.as_tensor(times, dtype=torch.float64)
    poses = torch.as_tensor(poses, dtype=torch.float64)
    if times.ndim != 1 or times.shape[0] < 1:
        raise HeadsetInputError(f"{what}: times must have shape [N] with N >= 1, got {tuple(times.shape)}")
    N = times.shape[0]
    if poses.ndim != 4 or poses.shape[0] != N or tuple(poses.shape[2:]) != (4, 4):
        raise HeadsetInputError(f"{what}: poses must have shape [{N}, K, 4, 4], got {tuple(poses.shape)}")
    K = poses.shape[1]
    valid = torch.ones(N, K, dtype=torch.bool) if valid is None else torch.as_tensor(valid, dtype=torch.bool)
    if tuple(valid.shape) != (N, K):
        raise HeadsetInputError(f"{what}: valid must have shape [{N}, {K}], got {tuple(valid.shape)}")
    if not torch.isfinite(times).all():
        raise HeadsetInputError(
            f"{what}: NaN or inf in the timestamps (sample {_first(~torch.isfinite(times))})"
        )
    step = times[1:] - times[:-1]
    if (step < 0).any():
        k = _first(step < 0) + 1
        raise HeadsetInputError(
            f"{what}: timestamps go backwards at sample {k} ({times[k - 1].item():.6f} s, then "
            f"{times[k].item():.6f} s); samples must be in time order"
        )
    finite = torch.isfinite(poses).all(-1).all(-1)
    bad = valid & ~finite
    if bad.any():
        n, k = (int(i) for i in torch.nonzero(bad)[0])
        raise HeadsetInputError(
            f"{what}: sample {n} (t = {times[n].item():.6f} s), tracker {k}: NaN or inf in a valid pose"
        )
    eye4 = torch.eye(4, dtype=torch.float64)
    poses = torch.where(valid[..., None, None], poses, eye4).clone()
    R = poses[..., :3, :3]
    err = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=torch.float64)).abs().amax((-1, -2))
    bottom = (poses[..., 3, :] - eye4[3]).abs().amax(-1)
    bad = valid & ((err > ROTATION_TOLERANCE) | (torch.linalg.det(R) <= 0) | (bottom > ROTATION_TOLERANCE))
    if bad.any():
        n, k = (int(i) for i in torch.nonzero(bad)[0])
        raise HeadsetInputError(
            f"{what}: sample {n} (t = {times[n].item():.6f} s), tracker {k}: not a rigid motion (rotation "
            f"block not orthonormal with det +1 within {ROTATION_TOLERANCE:g}, or bottom row not [0, 0, 0, 1])"
        )
    keep = torch.ones(N, dtype=torch.bool)
    keep[:-1] = step > 0  # of equal timestamps keep the last
    repeats = int((~keep).sum())
    return TrackedStream(
        times[keep].contiguous(), poses[keep].contiguous(), valid[keep].contiguous()
    ), repeats


def _first(mask: Tensor) -> int:
    return int(torch.nonzero(mask)[0, 0])


def interpolate_stream(stream: TrackedStream, query_times, max_gap: float = MAX_GAP) -> tuple[Tensor, Tensor]:
    """The stream at ``query_times`` [M] (seconds) -> ``(poses [M, K, 4, 4] float64, valid [M, K] bool)``:
    slerp + linear between the neighbouring samples; validity as in the module docstring (poses of invalid
    outputs are the identity)."""
    q = torch.as_tensor(query_times, dtype=torch.float64)
    if q.ndim != 1:
        raise HeadsetInputError(f"interpolate_stream: query_times must have shape [M], got {tuple(q.shape)}")
    if not (max_gap > 0):
        raise HeadsetInputError(f"interpolate_stream: max_gap must be positive, got {max_gap}")
    t, P, V = stream.times, stream.poses, stream.valid
    N = t.shape[0]
    # a query within TIME_TOLERANCE of a sample is on it, from either side (t0 + k / fps and a device's
    # timestamps minus its first agree only to rounding: 1e-13 s either way)
    i = torch.searchsorted(t, q + TIME_TOLERANCE, right=True) - 1  # t[i] <= q + tolerance
    inside = (i >= 0) & (q <= t[-1] + TIME_TOLERANCE)
    i = i.clamp(0, N - 1)
    j = (i + 1).clamp(max=N - 1)
    span = t[j] - t[i]
    w = torch.where(span > 0, (q - t[i]) / torch.where(span > 0, span, 1.0), torch.zeros_like(q)).clamp(0, 1)
    on_sample = (q - t[i]).abs() <= TIME_TOLERANCE
    w = torch.where(on_sample, torch.zeros_like(w), w)
    valid = inside[:, None] & V[i] & (on_sample[:, None] | (V[j] & (span <= max_gap)[:, None]))
    R0, R1 = P[i, :, :3, :3], P[j, :, :3, :3]
    R = R0 @ so3.exp(w[:, None, None] * so3.log(R0.transpose(-1, -2) @ R1))
    p = (1 - w)[:, None, None] * P[i, :, :3, 3] + w[:, None, None] * P[j, :, :3, 3]
    out = torch.eye(4, dtype=torch.float64).repeat(q.shape[0], P.shape[1], 1, 1)
    out[..., :3, :3] = R
    out[..., :3, 3] = p
    out = torch.where(valid[..., None, None], out, torch.eye(4, dtype=torch.float64))
    return out, valid


def resample_stream(
    stream: TrackedStream, fps: float = 30.0, max_gap: float = MAX_GAP, start: float | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The stream at ``start + k / fps`` for every k inside it (default ``start``: the first sample)
    -> ``(times [M], poses [M, K, 4, 4], valid [M, K])``."""
    if not (fps > 0):
        raise HeadsetInputError(f"resample_stream: fps must be positive, got {fps}")
    t0 = float(stream.times[0]) if start is None else float(start)
    span = float(stream.times[-1]) - t0
    M = int(span * fps + 1e-9) + 1 if span >= 0 else 0
    times = t0 + torch.arange(M, dtype=torch.float64) / fps
    poses, valid = interpolate_stream(stream, times, max_gap)
    return times, poses, valid
