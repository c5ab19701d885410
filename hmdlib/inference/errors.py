"""The exception raised for bad arguments to :mod:`hmdlib.inference`."""

from __future__ import annotations

from hmdlib.errors import HmdError

__all__ = ["InferenceInputError"]


class InferenceInputError(HmdError, ValueError):
    """An argument of an inference function has the wrong shape, type or value (the message names it)."""
