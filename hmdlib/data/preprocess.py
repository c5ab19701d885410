"""The paper's preprocessing (Dittadi et al. 2021, Sec. 5.1): resample to ~30 Hz, split by sequence, window,
and express every window in a canonical frame fixed by its **final** frame.

Steps, in order (each a function here, composed by :func:`hmdlib.data.datasets.prepare_sequences`):

1. :func:`downsample` keeps every ``k``-th frame, ``k = downsample_factor(fps)`` the integer that brings the
   rate closest to 30 Hz (120 -> 4, 100 -> 3, 60 -> 2, 50 -> 2, 30 -> 1). Plain decimation, as in the paper
   (no low-pass filter: mocap at >= 60 Hz has little energy above 15 Hz).
2. Sequences shorter than ``L_test = 64`` frames after resampling are dropped (counted in the manifest).
3. :func:`split_sequences` holds out ~5% of the sequences of each source dataset for test and ~5% of the
   remaining ones for validation, seeded, by sequence (never by window), at least one each when a dataset
   has >= 3 sequences.
4. Windows of ``L = 16`` (train, validation) or ``L_test = 64`` (test) frames with stride 4:
   ``floor((T - L) / stride) + 1`` windows for ``T >= L`` (:func:`num_windows`).
5. :func:`canonical_transforms`: a rigid motion ``C`` (a rotation about the vertical Y axis and a
   translation) such that, in the window's final frame, the reference joint is at the origin and its
   facing direction projected on the ground points along +Z. Every pose of the window is ``C @ T``.

Two canonical frames:

* ``"pelvis"`` (the paper's, default): reference joint = pelvis, heading = the pelvis +Z axis.
* ``"headset"`` (what a real headset knows): reference joint = head, heading = the head's +Z (forward) axis.
  No pelvis information enters the model inputs.

Vertical coordinate: by default (``keep_height=True``) the origin is on the floor (y = 0) *under* the
reference joint, so heights above the floor are kept: pelvis height tells crouching from standing, and a
headset knows its height above the floor. ``keep_height=False`` puts the reference joint itself at the
origin (the literal "pelvis at the origin").
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.skeleton import HEAD, PELVIS

Tensor = torch.Tensor

__all__ = [
    "TARGET_FPS",
    "TRAIN_LENGTH",
    "TEST_LENGTH",
    "STRIDE",
    "TEST_FRACTION",
    "VALIDATION_FRACTION",
    "FRAMES",
    "SPLITS",
    "PREPROCESS_VERSION",
    "check_frame",
    "downsample_factor",
    "downsample",
    "num_windows",
    "window_starts",
    "split_counts",
    "split_sequences",
    "heading_angle",
    "yaw_rotation",
    "canonical_transforms",
    "canonical_transform_from_reference",
]

TARGET_FPS = 30.0
TRAIN_LENGTH = 16
"""L: window length for training and validation (the sequence models' history, Sec. 5.1)."""
TEST_LENGTH = 64
"""L_test: window length for test; also the minimum sequence length kept."""
STRIDE = 4
TEST_FRACTION = 0.05
VALIDATION_FRACTION = 0.05
FRAMES = ("pelvis", "headset")
SPLITS = ("train", "validation", "test")
PREPROCESS_VERSION = 1
"""Bump when the preprocessing changes its output; part of every cache key."""

_REFERENCE_JOINT = {"pelvis": PELVIS, "headset": HEAD}


def check_frame(frame: str) -> str:
    """Validate a canonical-frame name (``"pelvis"`` or ``"headset"``); raises :class:`ConfigError`."""
    if frame not in FRAMES:
        raise ConfigError(f"frame: unknown canonical frame {frame!r}; choose one of {', '.join(FRAMES)}")
    return frame


def downsample_factor(fps: float, target_fps: float = TARGET_FPS) -> int:
    """The integer ``k >= 1`` minimising ``|fps / k - target_fps|`` (ties: the smaller ``k``).

    120 -> 4, 100 -> 3 (33.3 Hz), 60 -> 2, 50 -> 2 (25 Hz), 30 -> 1, 24 -> 1.
    """
    for name, value in (("fps", fps), ("target_fps", target_fps)):
        try:
            ok = math.isfinite(float(value)) and float(value) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise MotionDataError(f"{name}: frame rate must be positive and finite, got {value!r}")
    fps, target_fps = float(fps), float(target_fps)
    lo = max(1, math.floor(fps / target_fps))
    return min((lo, lo + 1), key=lambda k: (abs(fps / k - target_fps), k))


def downsample(sequence: MotionSequence, target_fps: float = TARGET_FPS) -> MotionSequence:
    """Every ``downsample_factor(sequence.fps)``-th frame, factors included (returns the input if k = 1)."""
    k = downsample_factor(sequence.fps, target_fps)
    return sequence if k == 1 else sequence.slice(0, sequence.num_frames, k)


def _check_window(length: int, stride: int) -> None:
    if not (isinstance(length, int) and length >= 1):
        raise ConfigError(f"length: window length must be a positive integer, got {length!r}")
    if not (isinstance(stride, int) and stride >= 1):
        raise ConfigError(f"stride: must be a positive integer, got {stride!r}")


def num_windows(num_frames: int, length: int, stride: int = STRIDE) -> int:
    """``floor((T - L) / stride) + 1`` for ``T >= L``, else 0."""
    _check_window(length, stride)
    return 0 if num_frames < length else (num_frames - length) // stride + 1


def window_starts(num_frames: int, length: int, stride: int = STRIDE) -> np.ndarray:
    """First frames of the windows of one sequence: ``0, stride, 2 stride, ...``; shape [num_windows] int64."""
    return np.arange(num_windows(num_frames, length, stride), dtype=np.int64) * stride


def split_counts(
    num_sequences: int, test_fraction: float = TEST_FRACTION, validation_fraction: float = VALIDATION_FRACTION
) -> tuple[int, int, int]:
    """(train, validation, test) sequence counts for one dataset of ``num_sequences`` sequences.

    ``n_test = round(test_fraction n)``, ``n_val = round(validation_fraction (n - n_test))``, each at least 1
    when ``n >= 3`` (so every split exists); with fewer than 3 sequences everything goes to train.
    """
    for name, f in (("test_fraction", test_fraction), ("validation_fraction", validation_fraction)):
        if not 0.0 <= f < 1.0:
            raise ConfigError(f"{name}: must be in [0, 1), got {f!r}")
    n = int(num_sequences)
    if n < 3:
        return n, 0, 0
    n_test = max(1, round(test_fraction * n)) if test_fraction > 0 else 0
    n_val = max(1, round(validation_fraction * (n - n_test))) if validation_fraction > 0 else 0
    n_train = n - n_test - n_val
    if n_train < 1:  # fractions near 1 on a tiny dataset: keep one training sequence
        n_val = max(0, n_val - 1)
        n_train = n - n_test - n_val
    return n_train, n_val, n_test


def split_sequences(
    keys: Sequence[tuple[str, str]],
    seed: int = 0,
    test_fraction: float = TEST_FRACTION,
    validation_fraction: float = VALIDATION_FRACTION,
) -> list[str]:
    """Assign each sequence to ``"train"``, ``"validation"`` or ``"test"``, per source dataset.

    keys: one ``(dataset, sequence_id)`` per sequence (ids unique within a dataset).
    Within a dataset the ids are sorted, then permuted by a generator seeded with ``(seed, crc32(dataset))``:
    the split depends only on the set of ids and the seed, not on the input order.
    Returns the split name of each key, in input order.
    """
    out = [""] * len(keys)
    by_dataset: dict[str, list[int]] = {}
    for i, (dataset, _) in enumerate(keys):
        by_dataset.setdefault(dataset, []).append(i)
    for dataset, members in by_dataset.items():
        ids = [keys[i][1] for i in members]
        if len(set(ids)) != len(ids):
            raise MotionDataError(f"dataset {dataset!r}: duplicate sequence ids, cannot split by sequence")
        order = sorted(members, key=lambda i: keys[i][1])
        rng = np.random.default_rng([int(seed), zlib.crc32(dataset.encode())])
        order = [order[j] for j in rng.permutation(len(order))]
        n_train, n_val, n_test = split_counts(len(order), test_fraction, validation_fraction)
        for rank, i in enumerate(order):
            out[i] = "test" if rank < n_test else "validation" if rank < n_test + n_val else "train"
    return out


def heading_angle(rotations: Tensor) -> Tensor:
    """Yaw ``psi`` of a joint's facing direction: its +Z axis projected on the ground (XZ plane).

    ``R_y(psi) e_z = (sin psi, 0, cos psi)`` points along the projection, ``psi = atan2(f_x, f_z)``.
    When the +Z axis is (nearly) vertical (lying down, looking at the floor) the projection is unstable, so
    the +Y (up) axis, which then lies near the ground, is used instead (tilted forward, up becomes forward).

    rotations: shape=[..., 3, 3] -> shape=[...] radians
    """
    forward = rotations[..., [0, 2], 2]
    up = rotations[..., [0, 2], 1]
    flat = forward.norm(dim=-1, keepdim=True) < 1e-3
    f = torch.where(flat, up, forward)
    return torch.atan2(f[..., 0], f[..., 1])


def yaw_rotation(angle: Tensor) -> Tensor:
    """Rotation about +Y by ``angle`` radians. shape=[...] -> shape=[..., 3, 3]"""
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).unflatten(-1, (3, 3))


def canonical_transforms(final_poses: Tensor, frame: str = "pelvis", keep_height: bool = True) -> Tensor:
    """World-to-canonical rigid motions ``C`` of windows, from the global poses of their final frame.

    With ``T_r`` the reference joint's pose (pelvis for ``frame="pelvis"``, head for ``"headset"``),
    ``psi`` its heading (:func:`heading_angle`) and ``o`` its position (``o_y := 0`` when ``keep_height``):
    ``C = [[R_y(-psi), -R_y(-psi) o], [0, 1]]``, so that in ``C @ T_r`` the joint faces +Z on the ground plane
    and sits above (or at) the origin. Pose ``T`` of any frame of the window becomes ``C @ T``.

    final_poses: shape=[..., 22, 4, 4] -> shape=[..., 4, 4]
    """
    joint = _REFERENCE_JOINT[check_frame(frame)]
    return canonical_transform_from_reference(final_poses[..., joint, :, :], keep_height)


def canonical_transform_from_reference(reference: Tensor, keep_height: bool = True) -> Tensor:
    """The ``C`` of :func:`canonical_transforms` from the reference joint's pose alone (e.g. a live head pose).

    reference: shape=[..., 4, 4] -> shape=[..., 4, 4]
    """
    R = yaw_rotation(-heading_angle(reference[..., :3, :3]))
    origin = reference[..., :3, 3].clone()
    if keep_height:
        origin[..., 1] = 0.0
    C = torch.zeros(*R.shape[:-2], 4, 4, dtype=reference.dtype, device=reference.device)
    C[..., :3, :3] = R
    C[..., :3, 3] = -(R @ origin[..., None])[..., 0]
    C[..., 3, 3] = 1.0
    return C
