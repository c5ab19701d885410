"""Resampling a clip to a frame rate: the one resampler (the preprocessing, load_source, the augmentation).

Rates that an integer step reaches are decimated as in the paper; any other rate is interpolated (slerp of the
local rotations, a linear root). Its own module so that :mod:`hmdlib.data.datasets` and
:mod:`hmdlib.data.augment` both use it without importing each other.
"""

from __future__ import annotations

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence, check_source_fps
from hmdlib.data.preprocess import TARGET_FPS, downsample, downsample_factor
from hmdlib.data.windows import RATE_TOLERANCE
from hmdlib.geometry import so3

__all__ = ["resample", "decimation_factor"]


def resample(sequence: MotionSequence, target_fps: float = TARGET_FPS) -> MotionSequence:
    """``sequence`` at exactly ``target_fps`` (within ``RATE_TOLERANCE``), so that every window's frame rate is
    the one it is labelled with.

    Rates that an integer ``k`` brings within 1 % of the target (30, 60, 120, 240 Hz; BVH's 30.00003) are
    decimated, every ``k``-th frame as in the paper (:func:`hmdlib.data.preprocess.downsample`: 30 Hz data is
    returned as it is). Any other rate (100 Hz, whose decimation gives 33.3 Hz; 50, 25, 24 Hz) is
    **interpolated** at ``t = n / target_fps`` inside the clip: rotations by slerp between the two nearest
    source frames (``R0 exp(w log(R0^T R1))``), the root linearly, factors from the nearest frame. Our choice:
    decimating 100 Hz to 33.3 Hz and labelling it 30 Hz made velocities and jitter 11 % wrong.
    Raises :class:`MotionDataError` for a frame rate outside :data:`SOURCE_FPS_RANGE`.
    """
    fps = check_source_fps(sequence.fps, f"{sequence.provenance.source} ({sequence.name})")
    if decimation_factor(fps, target_fps) is not None:
        return downsample(sequence, target_fps)
    return _interpolate(sequence, float(target_fps))


def decimation_factor(fps: float, target_fps: float) -> int | None:
    """The factor ``k`` when every ``k``-th frame gives ``target_fps`` within ``RATE_TOLERANCE``, else None."""
    k = downsample_factor(fps, target_fps)
    return k if abs(fps / k - target_fps) <= RATE_TOLERANCE * target_fps else None


def _interpolate(sequence: MotionSequence, target_fps: float) -> MotionSequence:
    T, fps = sequence.num_frames, float(sequence.fps)
    n = int(np.floor((T - 1) * target_fps / fps + 1e-9)) + 1  # output frames inside [0, (T - 1) / fps]
    u = np.arange(n, dtype=np.float64) * (fps / target_fps)  # source frame position of each output frame
    i0 = np.minimum(np.floor(u).astype(np.int64), max(T - 2, 0))
    i1 = np.minimum(i0 + 1, T - 1)
    w = torch.from_numpy(u - i0)
    R = sequence.local_rotations.double()
    R0, R1 = R[i0], R[i1]
    rel = so3.log(R0.transpose(-1, -2) @ R1)  # [n, 22, 3]
    local = R0 @ so3.exp(w[:, None, None] * rel)
    root = sequence.root_position.double()
    position = (1 - w)[:, None] * root[i0] + w[:, None] * root[i1]
    nearest = np.minimum(np.rint(u).astype(np.int64), T - 1)
    return MotionSequence(
        name=sequence.name,
        local_rotations=local.float().contiguous(),
        root_position=position.float().contiguous(),
        fps=target_fps,
        provenance=sequence.provenance,
        skeleton=sequence.skeleton,
        factors={key: np.asarray(v)[nearest] for key, v in sequence.factors.items()},
    )
