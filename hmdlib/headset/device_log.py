"""Headset logs made from motion, as a device would record them: for examples and tests.

:func:`device_log_from_motion` takes any :class:`~hmdlib.data.MotionSequence` (the synthetic world, or real
motion from :func:`hmdlib.data.load_source`) and plays the device: the head and wrist joints become a
headset's centre eye and two controller grip poses (the inverse of the offsets,
:mod:`hmdlib.headset.offsets`), placed in a device world with its own heading and origin, converted to the
device's convention, sampled at the device's rate with timing jitter (the pose is the motion's at the
jittered time, interpolated by :func:`hmdlib.headset.resample.interpolate_stream`), with a stretch where
one controller is lost (flagged invalid, its values zeroed as some runtimes do), one sample delivered twice
and one missing. Deterministic given ``seed``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hmdlib.data.preprocess import yaw_rotation
from hmdlib.headset.conventions import get_convention, pose_to_position_quaternion, smpl_to_device
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.headset.log import HeadsetLog
from hmdlib.headset.offsets import DEFAULT_OFFSETS, TRACKERS, TrackerOffsets
from hmdlib.headset.resample import interpolate_stream, make_stream
from hmdlib.skeleton import HEAD_AND_HANDS

__all__ = ["device_log_from_motion", "synthetic_device_log"]


def device_log_from_motion(
    sequence,
    convention: str = "unity",
    rate: float = 90.0,
    jitter: float = 0.002,
    dropouts: tuple[tuple[str, float, float], ...] = (("left", 0.8, 1.2),),
    repeated: int = 1,
    missing: int = 1,
    device_yaw: float = 40.0,
    device_origin: tuple[float, float, float] = (0.6, 0.0, -1.1),
    offsets: TrackerOffsets | None = DEFAULT_OFFSETS,
    seed: int = 0,
) -> HeadsetLog:
    """A headset log of ``sequence`` (module docstring).

    convention: the device's; rate: Hz; jitter: standard deviation of the timestamps (s, clipped to 40 % of
    a period); dropouts: (tracker, start s, end s) where that tracker is invalid; repeated / missing: how
    many samples are delivered twice / dropped (never the first or last); device_yaw (degrees) and
    device_origin (metres, SMPL axes): where the device's world frame sits in the motion's (the floor
    stays at y = 0 unless device_origin[1] moves it: the device's floor is then at y = -device_origin[1]).
    """
    conv = get_convention(convention)
    for tracker, _, _ in dropouts:
        if tracker not in TRACKERS:
            raise HeadsetInputError(f"device_log_from_motion: unknown tracker {tracker!r} in dropouts")
    rng = np.random.default_rng(seed)
    joints = sequence.global_poses().double()[:, list(HEAD_AND_HANDS)]  # [T, 3, 4, 4]
    trackers = joints if offsets is None else offsets.joint_to_tracker(joints)
    T = joints.shape[0]
    motion, _ = make_stream(torch.arange(T, dtype=torch.float64) / sequence.fps, trackers)
    duration = (T - 1) / sequence.fps
    n = int(math.floor(duration * rate)) + 1
    times = np.arange(n) / rate + np.clip(rng.normal(0.0, jitter, n), -0.4 / rate, 0.4 / rate)
    times = np.sort(np.clip(times, 0.0, duration))
    times[0] = 0.0
    poses, _ = interpolate_stream(motion, torch.from_numpy(times))
    # the device's world: W maps motion (SMPL) coordinates to the device's, in SMPL axes
    W = torch.eye(4, dtype=torch.float64)
    W[:3, :3] = yaw_rotation(torch.tensor(math.radians(device_yaw), dtype=torch.float64))
    W[:3, 3] = -(W[:3, :3] @ torch.tensor(device_origin, dtype=torch.float64))
    device = smpl_to_device(W @ poses, conv)
    positions, quaternions = pose_to_position_quaternion(device)
    valid = torch.ones(n, 3, dtype=torch.bool)
    t = torch.from_numpy(times)
    for tracker, start, end in dropouts:
        lost = (t >= start) & (t < end)
        k = TRACKERS.index(tracker)
        valid[lost, k] = False
        positions[lost, k] = 0.0
        quaternions[lost, k] = 0.0
    keep = np.ones(n, dtype=bool)
    inner = np.arange(1, n - 1)
    drop = rng.choice(inner, size=min(missing, len(inner)), replace=False) if missing else []
    keep[drop] = False
    index = np.nonzero(keep)[0]
    candidates = [i for i in range(1, len(index) - 1)]
    twice = rng.choice(candidates, size=min(repeated, len(candidates)), replace=False) if repeated else []
    index = np.sort(np.concatenate([index, index[np.asarray(twice, dtype=np.int64)]]))
    index = torch.from_numpy(index)
    return HeadsetLog(
        times=t[index].contiguous(),
        positions=positions[index].contiguous(),
        quaternions=quaternions[index].contiguous(),
        valid=valid[index].contiguous(),
        convention=conv.name,
        source=f"device_log_from_motion({sequence.name})",
    )


def synthetic_device_log(
    seconds: float = 4.0,
    seed: int = 0,
    activities=("walk", "wave:left"),
    convention: str = "unity",
    start: float = 1.0,
    **kwargs,
) -> tuple[HeadsetLog, object]:
    """A device log of ``seconds`` of synthetic motion (:func:`hmdlib.data.synthetic.generate_sequence`,
    made at 120 Hz so the device's samples interpolate smooth motion, and cut from ``start`` seconds into a
    sequence of at least 4 s: the activities need seconds to unfold and blend, and a sequence of under a
    second on its own can crouch to the floor) -> ``(log, the motion clip)``; kwargs as
    :func:`device_log_from_motion` (its times start at 0 with the clip)."""
    from hmdlib.data.synthetic import generate_sequence

    fps = 120.0
    whole = generate_sequence(
        max(seconds, 4.0) + start, seed, fps=fps, activities=list(activities) if activities else None
    )
    sequence = whole.slice(int(round(start * fps)), int(round((start + seconds) * fps)) + 1)
    return device_log_from_motion(sequence, convention=convention, seed=seed, **kwargs), sequence
