"""The exception raised for bad headset input: a log file, a stream or an argument of :mod:`hmdlib.headset`."""

from __future__ import annotations

from hmdlib.errors import MotionDataError

__all__ = ["HeadsetInputError"]


class HeadsetInputError(MotionDataError):
    """Headset poses, timestamps or a headset log are invalid: a wrong shape, NaN/inf in a sample flagged
    valid, a quaternion that is not unit within :data:`hmdlib.headset.conventions.QUATERNION_TOLERANCE`,
    timestamps that go backwards, a tracker never valid. The message names the file or argument, the
    tracker and the sample (an unknown convention name is a :class:`~hmdlib.errors.ConfigError`)."""
