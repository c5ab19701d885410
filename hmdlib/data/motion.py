"""The in-memory representation every motion source converts to.

A :class:`MotionSequence` holds local joint rotations on the SMPL-22 skeleton plus the world position
of the pelvis, in hmdlib's world frame: **Y up**, metres, the floor at y = 0 where the source has one.
Its global SE(3) poses are ``forward_kinematics(local_rotations, root_position, skeleton)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from hmdlib.errors import MotionDataError
from hmdlib.skeleton import NUM_JOINTS, Skeleton, forward_kinematics

__all__ = ["Provenance", "MotionSequence", "SOURCE_FPS_RANGE", "check_source_fps"]


@dataclass(frozen=True)
class Provenance:
    """Where a sequence came from: enough to credit and to re-import it."""

    source: str
    """Source path (or ``"synthetic"``)."""
    dataset: str
    """Dataset tag, e.g. ``"synthetic"``, ``"bandai"``, ``"cmu"``, ``"amass/CMU"``."""
    licence: str
    """Licence tag, e.g. ``"CC BY-NC 4.0"``."""
    source_fps: float
    """Frame rate of the source file, before any resampling."""


@dataclass
class MotionSequence:
    """One motion clip.

    local_rotations: shape=[T, 22, 3, 3] float32, parent-relative, SMPL joint order
    root_position: shape=[T, 3] float32, world position of the pelvis joint (metres, Y up)
    fps: frames per second of *this* tensor (after any downsampling)
    factors: per-frame latent factors (synthetic data), each an array of shape [T]
    """

    name: str
    local_rotations: torch.Tensor
    root_position: torch.Tensor
    fps: float
    provenance: Provenance
    skeleton: Skeleton = field(default_factory=Skeleton.smpl_mean)
    factors: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        T = self.local_rotations.shape[0] if self.local_rotations.ndim else 0
        where = f"{self.provenance.source} ({self.name})"
        if tuple(self.local_rotations.shape[1:]) != (NUM_JOINTS, 3, 3):
            raise MotionDataError(
                f"{where}: local_rotations must have shape [T, 22, 3, 3], got {tuple(self.local_rotations.shape)}"
            )
        if tuple(self.root_position.shape) != (T, 3):
            raise MotionDataError(
                f"{where}: root_position must have shape [{T}, 3], got {tuple(self.root_position.shape)}"
            )
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MotionDataError(f"{where}: frame rate must be positive and finite, got {self.fps}")
        if not (torch.isfinite(self.local_rotations).all() and torch.isfinite(self.root_position).all()):
            raise MotionDataError(f"{where}: NaN or inf in the motion")
        for key, value in self.factors.items():
            if len(value) != T:
                raise MotionDataError(f"{where}: factor {key!r} has {len(value)} frames, motion has {T}")

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.num_frames / self.fps

    def global_poses(self) -> torch.Tensor:
        """Global SE(3) poses of all joints by forward kinematics, shape=[T, 22, 4, 4]."""
        return forward_kinematics(self.local_rotations, self.root_position, self.skeleton)

    def joint_positions(self) -> torch.Tensor:
        """World joint positions, shape=[T, 22, 3]."""
        return self.global_poses()[..., :3, 3]

    def slice(self, start: int, stop: int, step: int = 1) -> MotionSequence:
        """Frames ``start:stop:step`` (frame rate divided by ``step``), factors included."""
        return MotionSequence(
            name=self.name,
            local_rotations=self.local_rotations[start:stop:step].contiguous(),
            root_position=self.root_position[start:stop:step].contiguous(),
            fps=self.fps / step,
            provenance=self.provenance,
            skeleton=self.skeleton,
            factors={k: np.asarray(v)[start:stop:step] for k, v in self.factors.items()},
        )


# -- the one rule for source frame rates (importers, load_source, prepare_sequences) -----------------------
SOURCE_FPS_RANGE = (20.0, 2000.0)
"""Source frame rates (Hz) hmdlib accepts: slower clips cannot reach ~30 Hz without inventing most frames,
and no motion-capture system records bodies faster than 2 kHz (such a rate is a corrupt header)."""


def check_source_fps(fps, where: str) -> float:
    """The rule for a frame rate: a real number of Hz within :data:`SOURCE_FPS_RANGE` -> ``float(fps)``.

    where: the file or sequence, for the message. Raises :class:`MotionDataError` ``"{where}: ..."``.
    """
    try:
        value = float(fps)
        ok = bool(np.isfinite(value)) and SOURCE_FPS_RANGE[0] <= value <= SOURCE_FPS_RANGE[1]
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        lo, hi = SOURCE_FPS_RANGE
        raise MotionDataError(
            f"{where}: frame rate (fps) must be a number of Hz in [{lo:g}, {hi:g}], got {fps!r}"
        )
    return value
