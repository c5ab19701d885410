"""From a headset log to the model's input and to a body: the steps of ``hmd stream`` as functions.

    log (device convention, device rate)
      -> poses: quaternions -> matrices, change of basis (conventions), tracker -> joint (offsets)
      -> resampled to 30 Hz on SE(3), validity carried (resample)
      -> calibrated: floor at y = 0, +Z the start heading (calibration)
      -> lost trackers held (calibration.hold_last_valid)
      -> StreamingPredictor(model, canonicalize="headset") frame by frame -> bodies [M, 22, 4, 4]
         (a model with a validity mask gets the lost hands as its mask, not the held poses)

:func:`headset_input` does all but the last step and returns a :class:`HeadsetInput`; :func:`stream_bodies`
runs a model over it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hmdlib.data.preprocess import TARGET_FPS
from hmdlib.errors import ConfigError
from hmdlib.headset.calibration import (
    CALIBRATION_SECONDS,
    MAX_HEAD_GAP,
    Calibration,
    check_fixed_calibration,
    estimate_calibration,
    hold_last_valid,
)
from hmdlib.headset.conventions import device_to_smpl, get_convention, pose_from_position_quaternion
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.headset.log import HeadsetLog
from hmdlib.headset.offsets import DEFAULT_OFFSETS, TrackerOffsets
from hmdlib.headset.resample import MAX_GAP, TrackedStream, make_stream, resample_stream

Tensor = torch.Tensor

__all__ = ["HeadsetInput", "joints_from_device", "log_to_stream", "headset_input", "stream_bodies"]


@dataclass(frozen=True)
class HeadsetInput:
    """A log ready for a model: times [M] (s, from the log's first sample), poses [M, 3, 4, 4] float64 of
    the head and wrist joints (SMPL frame, calibrated, lost trackers held), valid [M, 3] (tracked after
    resampling), held [M, 3] (= ~valid: the pose was held), fps, the calibration, and counts of the raw
    log (samples, repeated samples merged)."""

    times: Tensor
    poses: Tensor
    valid: Tensor
    held: Tensor
    fps: float
    calibration: Calibration
    convention: str
    raw_samples: int
    repeated_samples: int

    @property
    def num_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def untracked_hands(self) -> tuple[str, ...]:
        """The hands ("left", "right") tracked in no frame: only a model with a validity mask streams them."""
        return tuple(name for k, name in ((1, "left"), (2, "right")) if not bool(self.valid[:, k].any()))


def log_to_stream(
    log: HeadsetLog, convention: str | None = None, offsets: TrackerOffsets | None = DEFAULT_OFFSETS
) -> tuple[TrackedStream, int, str]:
    """The log's joint poses in hmdlib's frame at the device's times -> ``(stream, repeats merged,
    convention name)``. ``convention`` overrides the log's own; one of them must name it. ``offsets=None``:
    no offsets (the log already holds SMPL joints)."""
    if convention is None and log.convention is None:
        raise ConfigError(
            f"{log.source}: the log does not name its convention; give one (openxr, unity or hmdlib)"
        )
    conv = get_convention(convention if convention is not None else log.convention)
    poses = joints_from_device(log.positions, log.quaternions, log.valid, conv, offsets, log.source)
    stream, repeats = make_stream(log.times - log.times[0], poses, log.valid, log.source)
    return stream, repeats, conv.name


def joints_from_device(
    positions: Tensor,
    quaternions: Tensor,
    valid: Tensor,
    convention,
    offsets: TrackerOffsets | None = DEFAULT_OFFSETS,
    what: str = "headset sample",
) -> Tensor:
    """Tracker samples in a device convention -> joint poses in hmdlib's frame: position + quaternion ->
    4x4, change of basis, tracker -> joint offset. positions [..., 3, 3], quaternions [..., 3, 4] (x, y, z,
    w), valid [..., 3] -> [..., 3, 4, 4] float64 (the identity where invalid; invalid values are not read)."""
    valid = torch.as_tensor(valid, dtype=torch.bool)
    positions = torch.as_tensor(positions, dtype=torch.float64)
    quaternions = torch.as_tensor(quaternions, dtype=torch.float64)
    batch = tuple(valid.shape)
    if (
        len(batch) < 1
        or batch[-1] != 3
        or tuple(positions.shape) != (*batch, 3)
        or tuple(quaternions.shape) != (*batch, 4)
    ):
        raise HeadsetInputError(
            f"{what}: positions [..., 3, 3], quaternions [..., 3, 4] and valid [..., 3] (head, left, right) "
            f"expected, got {tuple(positions.shape)}, {tuple(quaternions.shape)}, {batch}"
        )
    q = torch.where(valid[..., None], quaternions, quaternions.new_tensor([0, 0, 0, 1.0]))
    p = torch.where(valid[..., None], positions, torch.zeros((), dtype=torch.float64))
    poses = device_to_smpl(pose_from_position_quaternion(p, q, what), get_convention(convention))
    if offsets is not None:
        poses = offsets.tracker_to_joint(poses)
    return torch.where(valid[..., None, None], poses, torch.eye(4, dtype=torch.float64))


def headset_input(
    log: HeadsetLog,
    convention: str | None = None,
    offsets: TrackerOffsets | None = DEFAULT_OFFSETS,
    fps: float = 30.0,
    max_gap: float = MAX_GAP,
    calibration: Calibration | None = None,
    calibration_seconds: float | None = None,
    floor_height: float | None = None,
    head_height: float | None = None,
    max_head_gap: float = MAX_HEAD_GAP,
    require_hands: bool = True,
) -> HeadsetInput:
    """A headset log as the model's input (module docstring): converted, resampled to ``fps`` (the models
    need 30, :data:`~hmdlib.data.preprocess.TARGET_FPS`: :func:`stream_bodies`), calibrated (a fixed
    ``calibration``, or estimated from the first ``calibration_seconds``, default
    :data:`~hmdlib.headset.calibration.CALIBRATION_SECONDS`, with ``floor_height`` / ``head_height``,
    :func:`~hmdlib.headset.calibration.estimate_calibration`; with a ``calibration`` these three are an
    error), lost trackers held. ``require_hands=False``: a hand never tracked in the whole log is not an
    error (its frames are all invalid, its poses the identity), for a model with a validity mask
    (:func:`stream_bodies` refuses it for another). Errors name the log."""
    check_fixed_calibration(calibration, calibration_seconds, floor_height, head_height, "headset_input")
    if calibration_seconds is None:
        calibration_seconds = CALIBRATION_SECONDS
    stream, repeats, name = log_to_stream(log, convention, offsets)
    times, poses, valid = resample_stream(stream, fps, max_gap)
    if times.shape[0] < 1 or not valid[:, 0].any():
        raise HeadsetInputError(f"{log.source}: the head is never tracked")
    try:
        if calibration is None:
            calibration = estimate_calibration(
                times, poses[:, 0], valid[:, 0], calibration_seconds, floor_height, head_height
            )
        poses = torch.where(valid[..., None, None], calibration.apply(poses), poses)
        filled, held = hold_last_valid(poses, valid, fps, max_head_gap, require_hands)
    except HeadsetInputError as exc:
        raise HeadsetInputError(f"{log.source}: {exc}") from None
    return HeadsetInput(times, filled, valid, held, float(fps), calibration, name, log.num_samples, repeats)


def stream_bodies(
    model, frames: HeadsetInput, frame: str = "headset", jit: bool = False, progress=None
) -> Tensor:
    """The model's body for each frame, from :class:`~hmdlib.models.StreamingPredictor` with
    ``canonicalize="headset"`` (world coordinates in and out) -> [M, 22, 4, 4] float64.

    frame: the frame the model was trained in. ``"headset"`` is what a live stream needs. ``"pelvis"``
    (the course's models) is accepted as an approximation: the window is expressed in the head's frame,
    whose origin is the head's ground point, where the model expects the pelvis's (a few centimetres off
    standing, more when bending); the caller is told so by the CLI. progress: a callable(frame) or None.
    A model with ``input_mask`` is given each frame's validity (the hands as tracked after resampling; the
    head as tracked, held over its short losses), so it never reads a held hand pose; another model streams
    the held poses.
    """
    from hmdlib.models.streaming import StreamingPredictor

    if frame not in ("headset", "pelvis"):
        raise ConfigError(f"stream_bodies: frame must be 'headset' or 'pelvis', got {frame!r}")
    if float(frames.fps) != TARGET_FPS:  # the 16-frame history would span another time: a wrong body
        raise ConfigError(
            f"stream_bodies: the frames are at {frames.fps:g} Hz; the models are trained at {TARGET_FPS:g} Hz "
            f"(the preprocessing resamples every data set to hmdlib.data.TARGET_FPS): make them with "
            f"headset_input(..., fps={TARGET_FPS:g})"
        )
    first = next(model.parameters())
    predictor = StreamingPredictor(model, jit=jit, canonicalize="headset")
    x = frames.poses.to(dtype=first.dtype, device=first.device)
    valid = None
    if frames.untracked_hands and not getattr(model, "input_mask", False):
        raise HeadsetInputError(
            f"stream_bodies: the {' and '.join(frames.untracked_hands)} hand is never tracked, and the model has no validity mask "
            "(input_mask): it has no pose to hold"
        )
    if getattr(model, "input_mask", False):
        valid = frames.valid.clone()
        valid[:, 0] = True  # the head is held over short losses (hold_last_valid); longer ones raised
    out = torch.empty(frames.num_frames, 22, 4, 4, dtype=torch.float64)
    for m in range(frames.num_frames):
        out[m] = predictor.step(x[m], None if valid is None else valid[m]).double().cpu()
        if progress is not None:
            progress(m)
    return out
