"""Live use: device samples in, one at a time, 30 Hz model input out, the same as the offline path.

:class:`LiveHeadset` does for a live stream what :func:`hmdlib.headset.pipeline.headset_input` does for a
log, sample by sample, and gives the same frames (tested): each :meth:`LiveHeadset.push` of a device
sample returns the 30 Hz frames that it completes. A frame at time ``t`` needs the first sample after
``t`` (slerp between the two around it), so the added latency is one device sample (11 ms at 90 Hz), plus,
at the start only:

* with ``calibration=None`` the first ``calibration_seconds`` (0.5 s) of frames are held back until the
  calibration (floor, start heading, :mod:`hmdlib.headset.calibration`) is known, then released at once;
* frames are released once every tracker has been valid once (before that a tracker has no pose to hold:
  offline it takes its first valid one).

A sample with the time of the previous one replaces it (a repeat, the later kept) for the frames after it;
the frames before it were made from the first copy, which offline is replaced on both sides (the same
frames when the two copies are equal, as a sample delivered twice is); an earlier time, a bad
shape or a non-unit quaternion raise
:class:`~hmdlib.headset.errors.HeadsetInputError` and leave the state as it was. A head lost for longer
than ``max_head_gap`` raises when the gap gets that long. :meth:`LiveHeadset.flush` at the end of a
stream releases the frame that falls on the last sample, and raises, as the offline path does, when a
tracker was never tracked (a stream shorter than ``max_head_gap`` without the head). A tracker flagged
valid with NaN/inf values or a position of exactly (0, 0, 0) is taken as lost
(:func:`hmdlib.headset.log.reported_lost`).

    live = LiveHeadset("unity")
    predictor = StreamingPredictor(model, canonicalize="headset")
    for t, positions, quaternions, valid in device:            # [3, 3], [3, 4] (x, y, z, w), [3]
        for frame in live.push(t, positions, quaternions, valid):
            body = predictor.step(frame.poses.float())           # [22, 4, 4]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hmdlib.headset.calibration import (
    CALIBRATION_SECONDS,
    MAX_HEAD_GAP,
    Calibration,
    check_calibration_arguments,
    check_fixed_calibration,
    check_max_head_gap,
    estimate_calibration,
)
from hmdlib.headset.conventions import get_convention
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.headset.log import reported_lost
from hmdlib.headset.offsets import DEFAULT_OFFSETS, TrackerOffsets
from hmdlib.headset.pipeline import joints_from_device
from hmdlib.headset.resample import MAX_GAP, TrackedStream, interpolate_stream

Tensor = torch.Tensor

__all__ = ["LiveHeadset", "LiveFrame"]


@dataclass(frozen=True)
class LiveFrame:
    """One 30 Hz frame: time (s from the first sample), poses [3, 4, 4] float64 (head and wrist joints,
    SMPL frame, calibrated, lost trackers held), valid [3] (tracked), held [3] (= ~valid)."""

    time: float
    poses: Tensor
    valid: Tensor
    held: Tensor


class LiveHeadset:
    """Device samples -> 30 Hz frames for :class:`~hmdlib.models.StreamingPredictor` (module docstring).

    convention, offsets, fps, max_gap, max_head_gap: as :func:`~hmdlib.headset.pipeline.headset_input`
    (``fps`` 30 for the models, which are trained at that rate; the predictor cannot check it);
    calibration: a fixed :class:`~hmdlib.headset.calibration.Calibration` (then the next three are an
    error), or None to estimate it from the first ``calibration_seconds`` (default 0.5) with ``floor_height``
    or ``head_height``.
    """

    def __init__(
        self,
        convention: str,
        offsets: TrackerOffsets | None = DEFAULT_OFFSETS,
        fps: float = 30.0,
        max_gap: float = MAX_GAP,
        calibration: Calibration | None = None,
        calibration_seconds: float | None = None,
        floor_height: float | None = None,
        head_height: float | None = None,
        max_head_gap: float = MAX_HEAD_GAP,
    ):
        self.convention = get_convention(convention)
        self.offsets = offsets
        if not (fps > 0 and max_gap > 0):
            raise HeadsetInputError(f"LiveHeadset: fps and max_gap must be positive, got {fps}, {max_gap}")
        check_max_head_gap(max_head_gap, "LiveHeadset")
        check_fixed_calibration(calibration, calibration_seconds, floor_height, head_height, "LiveHeadset")
        if calibration_seconds is None:
            calibration_seconds = CALIBRATION_SECONDS
        if calibration is None:
            check_calibration_arguments(calibration_seconds, floor_height, head_height, "LiveHeadset")
        self.fps, self.max_gap, self.max_head_gap = float(fps), float(max_gap), float(max_head_gap)
        self.calibration = calibration
        self._calibration_args = (calibration_seconds, floor_height, head_height)
        self._t0: float | None = None
        self._last: tuple[float, Tensor, Tensor] | None = None  # (t, poses [3, 4, 4], valid [3])
        self._tick = 0  # the next 30 Hz frame to make
        self._pending: list[tuple[float, Tensor, Tensor]] = []  # made, not yet released (uncalibrated)
        self._held: list[Tensor | None] = [None, None, None]  # the last valid pose of each tracker
        self._head_lost = 0

    def push(self, time: float, positions, quaternions, valid=(True, True, True)) -> list[LiveFrame]:
        """One device sample: time (s), positions [3, 3], quaternions [3, 4] (x, y, z, w), valid [3]
        (head, left, right) -> the frames it completes, oldest first (often none or one)."""
        t = float(time)
        if not math.isfinite(t):
            raise HeadsetInputError(f"LiveHeadset.push: time must be finite, got {time!r}")
        valid = torch.as_tensor(valid, dtype=torch.bool)
        positions = torch.as_tensor(positions, dtype=torch.float64)
        quaternions = torch.as_tensor(quaternions, dtype=torch.float64)
        if positions.shape == (3, 3) and quaternions.shape == (3, 4) and valid.shape == (3,):
            valid = valid & ~reported_lost(positions, quaternions)  # NaN or (0, 0, 0): lost (log.py)
        poses = joints_from_device(
            positions, quaternions, valid, self.convention, self.offsets, "LiveHeadset.push"
        )
        if self._last is None:
            self._t0, self._last = t, (0.0, poses, valid)
            return []
        t -= self._t0
        t_prev, p_prev, v_prev = self._last
        if t < t_prev:
            raise HeadsetInputError(
                f"LiveHeadset.push: time {t + self._t0:.6f} s is before the previous sample's "
                f"{t_prev + self._t0:.6f} s; samples must be in time order"
            )
        if t == t_prev:  # a repeated sample: the later one replaces it (no frame lies beyond it yet)
            self._last = (t, poses, valid)
            return []
        segment = TrackedStream(
            torch.tensor([t_prev, t], dtype=torch.float64),
            torch.stack([p_prev, poses]),
            torch.stack([v_prev, valid]),
        )
        ticks = []
        while self._tick / self.fps < t:
            ticks.append(self._tick / self.fps)
            self._tick += 1
        self._last = (t, poses, valid)
        return self._make(segment, ticks)

    def flush(self) -> list[LiveFrame]:
        """At the end of a stream: the frame on the last sample (if a tick falls on it) and any frames still
        held back for calibration. Raises HeadsetInputError when a tracker was never tracked, as
        :func:`~hmdlib.headset.pipeline.headset_input` does (a stream too short for the head-loss check);
        nothing pushed, nothing to flush."""
        if self._last is None:
            return []
        t, p, v = self._last
        ticks = []
        if abs(self._tick / self.fps - t) <= 1e-9 * max(1.0, t):
            ticks.append(self._tick / self.fps)
            self._tick += 1
        segment = TrackedStream(torch.tensor([t], dtype=torch.float64), p[None], v[None])
        frames = self._make(segment, ticks, final=True)
        return frames

    def _make(self, segment: TrackedStream, ticks: list[float], final: bool = False) -> list[LiveFrame]:
        if ticks:
            poses, valid = interpolate_stream(segment, torch.tensor(ticks, dtype=torch.float64), self.max_gap)
            for k, tick in enumerate(ticks):
                self._pending.append((tick, poses[k], valid[k]))
                self._check_head(bool(valid[k, 0]))
        if self.calibration is None:
            seconds, floor_height, head_height = self._calibration_args
            heads = [(tick, v[0]) for tick, _, v in self._pending if v[0]]
            if not heads and final:  # offline: "the head is never tracked", not an empty stream
                raise HeadsetInputError(self._never_tracked())
            if not heads or (not final and self._pending[-1][0] <= heads[0][0] + seconds):
                return []
            times = torch.tensor([tick for tick, _, _ in self._pending], dtype=torch.float64)
            self.calibration = estimate_calibration(
                times,
                torch.stack([p[0] for _, p, _ in self._pending]),
                torch.stack([v[0] for _, _, v in self._pending]),
                seconds,
                floor_height,
                head_height,
            )
        out: list[LiveFrame] = []
        C = self.calibration.transform()
        while self._pending:
            tick, poses, valid = self._pending[0]
            poses = torch.where(valid[:, None, None], C @ poses, poses)
            for k in range(3):
                if valid[k]:
                    self._held[k] = poses[k]
            if any(h is None for h in self._held):
                # offline, a tracker not yet seen takes its first valid pose: look ahead in the pending frames
                ahead = self._first_valid_ahead()
                if ahead is None:
                    if final:
                        raise HeadsetInputError(self._never_tracked())
                    return out
                for k in range(3):
                    if self._held[k] is None:
                        self._held[k] = ahead[k]
            filled = torch.stack([poses[k] if valid[k] else self._held[k] for k in range(3)])
            out.append(LiveFrame(tick, filled, valid.clone(), ~valid))
            self._pending.pop(0)
        return out

    def _first_valid_ahead(self) -> list[Tensor | None] | None:
        """For each tracker not yet held: its first valid (calibrated) pose among the pending frames; None
        when one of them has none yet (wait for more samples)."""
        C = self.calibration.transform()
        found: list[Tensor | None] = [None, None, None]
        for _, poses, valid in self._pending:
            for k in range(3):
                if self._held[k] is None and found[k] is None and valid[k]:
                    found[k] = C @ poses[k]
        if any(self._held[k] is None and found[k] is None for k in range(3)):
            return None
        return found

    def _never_tracked(self) -> str:
        """The message for the trackers with no valid frame made or pending (at the end of a stream)."""
        seen = [h is not None for h in self._held]
        for _, _, valid in self._pending:
            seen = [s or bool(v) for s, v in zip(seen, valid, strict=True)]
        names = [n for n, s in zip(("head", "left hand", "right hand"), seen, strict=True) if not s]
        verb = "is" if len(names) == 1 else "are"
        return (
            f"LiveHeadset: the {' and '.join(names)} {verb} never tracked (no valid sample after resampling)"
        )

    def _check_head(self, ok: bool) -> None:
        self._head_lost = 0 if ok else self._head_lost + 1
        if self._head_lost / self.fps > self.max_head_gap + 1e-9:
            raise HeadsetInputError(
                f"LiveHeadset: the head is lost for {self._head_lost / self.fps:.2f} s, longer than the "
                f"{self.max_head_gap:g} s that are held (max_head_gap)"
            )
