"""Calibration of a headset stream to hmdlib's world: the floor at y = 0 and the user facing +Z at the start;
and the policy for trackers that are lost.

**Yaw and origin.** A device's world frame has an arbitrary heading (where the runtime's origin faces) and
origin. :func:`estimate_calibration` takes the head's heading (:func:`hmdlib.data.preprocess.heading_angle`,
its +Z axis on the ground) averaged, as a circular mean, over the first ``seconds`` of valid head samples as
+Z, and the mean head position on the ground over the same samples as the origin of x and z. The models
are indifferent to both (``canonicalize="headset"`` expresses every window in the newest head pose's
frame); the exported body is then in front of the origin, facing +Z, as an SMPL body at rest.

**Floor.** Heights are not indifferent: the models read them. ``floor_height`` is the floor's y in the
device's world after the change of basis (0 for an OpenXR ``STAGE`` space, Unity's ``Floor`` tracking
origin, or a log made here); with a ``LOCAL``/eye-level space give ``head_height`` instead, the standing
height of the user's head joint (the SMPL mean body's is 1.49 m: :data:`SMPL_HEAD_HEIGHT`), and the floor
is put that far below the mean head height of the first ``seconds``. The calibration subtracts it.

``C = [[R_y(-psi), -R_y(-psi) o], [0, 1]]``, ``o = (x_0, floor, z_0)``: world poses ``T`` become ``C T``.

**Lost trackers** (:func:`hold_last_valid`). An invalid tracker is replaced by its **last valid pose**
(before its first valid sample, by its first valid one;
:func:`hmdlib.models.input_mask.hold_last_valid_poses`), and the frames where this happened are reported
(``held``). A hand may be lost for any length of time. The **head** is held across gaps of at most
``max_head_gap`` seconds (0.25 s by default); a longer head loss is an error
(:class:`~hmdlib.headset.errors.HeadsetInputError` naming the time span), since without the head the body
has no place. A model without a validity mask streams the held hands; a model with one (``input_mask``,
trained with tracker dropouts) is given the validity instead and ignores the held hand poses
(:func:`hmdlib.headset.pipeline.stream_bodies`); the held head is fed to both as tracked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hmdlib.data.preprocess import heading_angle, yaw_rotation
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.models.input_mask import hold_last_valid_poses

Tensor = torch.Tensor

__all__ = [
    "Calibration",
    "estimate_calibration",
    "hold_last_valid",
    "CALIBRATION_SECONDS",
    "MAX_HEAD_GAP",
    "SMPL_HEAD_HEIGHT",
]

CALIBRATION_SECONDS = 0.5
"""Seconds at the start of a stream whose head poses define +Z and the origin."""

MAX_HEAD_GAP = 0.25
"""Seconds: the longest head loss that is held; a longer one is an error."""

SMPL_HEAD_HEIGHT = 1.49
"""Metres: the head joint's height above the floor of the SMPL mean body standing (the synthetic world's
``stand``: 1.489 m), a ``head_height`` for a user of that size."""


@dataclass(frozen=True)
class Calibration:
    """yaw: heading of the device frame's start (radians, SMPL axes); origin_x, origin_z: the ground point
    under the start head; floor_height: the floor's y before calibration (metres)."""

    yaw: float = 0.0
    origin_x: float = 0.0
    origin_z: float = 0.0
    floor_height: float = 0.0

    def __post_init__(self):
        for name in ("yaw", "origin_x", "origin_z", "floor_height"):
            value = getattr(self, name)
            if not math.isfinite(_number(value, f"Calibration: {name}")):
                raise HeadsetInputError(f"Calibration: {name} must be a finite number, got {value!r}")

    def transform(self, dtype=torch.float64, device=None) -> Tensor:
        """``C`` [4, 4] (module docstring): calibrated = ``C @ world``."""
        R = yaw_rotation(torch.tensor(-self.yaw, dtype=dtype, device=device))
        o = torch.tensor([self.origin_x, self.floor_height, self.origin_z], dtype=dtype, device=device)
        C = torch.eye(4, dtype=dtype, device=device)
        C[:3, :3] = R
        C[:3, 3] = -(R @ o)
        return C

    def apply(self, poses: Tensor) -> Tensor:
        """``C @ poses``. [..., 4, 4] -> [..., 4, 4]"""
        return self.transform(poses.dtype, poses.device) @ poses


def estimate_calibration(
    times: Tensor,
    head: Tensor,
    valid: Tensor,
    seconds: float = CALIBRATION_SECONDS,
    floor_height: float | None = None,
    head_height: float | None = None,
) -> Calibration:
    """The calibration of a stream from its head joint poses (SMPL axes, offsets applied).

    times: [N]; head: [N, 4, 4]; valid: [N] bool. The first ``seconds`` after the first valid head sample
    define yaw and origin; ``floor_height`` (default 0) or ``head_height`` (not both) the floor.
    """
    check_calibration_arguments(seconds, floor_height, head_height, "estimate_calibration")
    valid = torch.as_tensor(valid, dtype=torch.bool)
    if not valid.any():
        raise HeadsetInputError("estimate_calibration: the head is never valid")
    t_first = times[valid][0]
    use = valid & (times <= t_first + seconds)
    psi = heading_angle(head[use][:, :3, :3])
    yaw = math.atan2(float(torch.sin(psi).mean()), float(torch.cos(psi).mean()))
    p = head[use][:, :3, 3].mean(0)
    if head_height is not None:
        floor = float(p[1]) - float(head_height)
    else:
        floor = 0.0 if floor_height is None else float(floor_height)
    return Calibration(yaw=yaw, origin_x=float(p[0]), origin_z=float(p[2]), floor_height=floor)


def check_calibration_arguments(
    seconds: float, floor_height: float | None, head_height: float | None, what: str
) -> None:
    """Raise HeadsetInputError naming ``what`` unless ``seconds`` is finite and >= 0 and the floor is given
    by at most one of ``floor_height`` / ``head_height``, finite (a NaN or a negative time would make a NaN
    calibration, and every body NaN)."""
    value = _number(seconds, f"{what}: calibration_seconds")
    if not (math.isfinite(value) and value >= 0):
        raise HeadsetInputError(f"{what}: calibration_seconds must be a finite number >= 0, got {seconds!r}")
    if floor_height is not None and head_height is not None:
        raise HeadsetInputError(f"{what}: give floor_height or head_height, not both")
    for name, value in (("floor_height", floor_height), ("head_height", head_height)):
        if value is not None and not math.isfinite(_number(value, f"{what}: {name}")):
            raise HeadsetInputError(f"{what}: {name} must be a finite number (metres), got {value!r}")


def check_fixed_calibration(
    calibration: Calibration | None,
    calibration_seconds: float | None,
    floor_height: float | None,
    head_height: float | None,
    what: str,
) -> None:
    """Raise HeadsetInputError naming ``what`` and the arguments when a fixed ``calibration`` comes with
    arguments that only an estimated one reads (they would be ignored: a floor the user asked for, not used)."""
    if calibration is None:
        return
    given = [
        name
        for name, value in (
            ("calibration_seconds", calibration_seconds),
            ("floor_height", floor_height),
            ("head_height", head_height),
        )
        if value is not None
    ]
    if given:
        names = " and ".join(given)
        raise HeadsetInputError(
            f"{what}: {names} given with a fixed calibration, which sets the floor, heading and origin itself "
            f"({names} would be ignored); give the Calibration (e.g. Calibration(floor_height=...)) or {names}"
        )


def check_max_head_gap(max_head_gap: float, what: str) -> None:
    """Raise HeadsetInputError naming ``what`` unless ``max_head_gap`` is a number >= 0 (inf: hold any loss)."""
    if not _number(max_head_gap, f"{what}: max_head_gap") >= 0:
        raise HeadsetInputError(f"{what}: max_head_gap must be a number >= 0 (seconds), got {max_head_gap!r}")


def _number(value, what: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise HeadsetInputError(f"{what} must be a number, got {value!r}") from None


def hold_last_valid(
    poses: Tensor,
    valid: Tensor,
    fps: float,
    max_head_gap: float = MAX_HEAD_GAP,
    require_hands: bool = True,
) -> tuple[Tensor, Tensor]:
    """Fill invalid trackers with their last valid pose (module docstring) -> ``(poses, held)``.

    poses: [M, 3, 4, 4] (head, left, right) at ``fps``; valid: [M, 3] bool -> filled poses [M, 3, 4, 4],
    held [M, 3] bool (True where a pose was filled in). Raises HeadsetInputError when a tracker is never
    valid (with ``require_hands=False`` only the head must be: a hand never tracked keeps its poses, for a
    model with a validity mask, which does not read them), or the head is lost for longer than
    ``max_head_gap`` seconds.
    """
    check_max_head_gap(max_head_gap, "hold_last_valid")
    valid = torch.as_tensor(valid, dtype=torch.bool)
    names = ("head", "left hand", "right hand")
    for k in range(valid.shape[1] if require_hands else 1):
        if not valid[:, k].any():
            raise HeadsetInputError(f"the {names[k]} is never tracked (no valid sample after resampling)")
    _check_head_gaps(valid[:, 0], fps, max_head_gap)
    return hold_last_valid_poses(poses, valid), ~valid


def _check_head_gaps(v: Tensor, fps: float, max_head_gap: float) -> None:
    run, start = 0, 0
    for m, ok in enumerate(v.tolist() + [True]):
        if not ok:
            if run == 0:
                start = m
            run += 1
            continue
        if run / fps > max_head_gap + 1e-9:
            raise HeadsetInputError(
                f"the head is lost for {run / fps:.2f} s (resampled frames {start}..{start + run - 1}, "
                f"t = {start / fps:.2f}..{(start + run - 1) / fps:.2f} s from the start), longer than the "
                f"{max_head_gap:g} s that are held (max_head_gap)"
            )
        run = 0
