"""hmdlib's own exception types: every message names the file or argument and what is wrong."""


class HmdError(Exception):
    """Base class of hmdlib's errors."""


class MotionDataError(HmdError, ValueError):
    """A motion file or sequence is malformed, unsupported or inconsistent (the message names the file)."""


class ConfigError(HmdError, ValueError):
    """A configuration file or field is invalid (the message names the field)."""


class CheckpointError(HmdError, ValueError):
    """A checkpoint cannot be loaded: missing, corrupt, or incompatible with the requested model."""


class GeometryError(HmdError, ValueError):
    """An argument to a geometry or skeleton function has the wrong shape or an invalid value."""


class StreamingInputError(HmdError, ValueError):
    """A frame given to :meth:`hmdlib.models.StreamingPredictor.step` is invalid: wrong type, shape, dtype or
    device, NaN/inf, a position out of range or a rotation that is not orthonormal. The message names the
    argument, the joint and the defect. Raised before any state changes: the predictor's history is as it was
    before the call, so the stream goes on with the next frame (the invalid one is dropped)."""


class ShortClipError(MotionDataError):
    """A motion clip is shorter than the preprocessing keeps (L_test frames at ~30 Hz); the message names the
    file and its length. ``sequence``: the clip itself, for callers that count and name what they drop."""

    def __init__(self, message: str, sequence=None):
        super().__init__(message)
        self.sequence = sequence
