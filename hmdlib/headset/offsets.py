"""Where the SMPL joints sit relative to what a device tracks: per-tracker rigid offsets.

A headset reports its centre eye and each controller its **grip pose**; the model wants the SMPL head joint
(15) and the wrists (20, 21). After the change of basis (:mod:`hmdlib.headset.conventions`) each tracker
pose ``T_tracker`` (world <- tracker, SMPL axes) gives its joint by a fixed offset on the right,

    T_joint = T_tracker @ O,       O = [[R_O, t_O], [0, 1]]:  the joint's pose in the tracker's frame,

and a joint gives back the tracker by ``T_joint @ O^-1`` (used to make device logs from motion).

The defaults (:data:`DEFAULT_OFFSETS`), our estimates, not measured on a device:

* **Head**: the view axes of OpenXR and Unity, converted, are already the SMPL head axes (+X left, +Y up,
  +Z forward): ``R_O = I``. The SMPL head joint (at the top of the neck, 1.49 m above the floor for the
  SMPL mean body standing in the synthetic world) is about 9 cm behind and 5 cm below the eyes (our
  estimate from adult head proportions), so ``t_O = (0, -0.05, -0.09)``.
* **Hands**: the OpenXR grip pose (also WebXR's ``gripSpace``, Unity OpenXR's ``devicePose``/``gripPose``
  with its z flip) is defined by the hand, not the controller model: origin at the centroid of the closed
  fist, +X normal to the palm (out of the palm for the left hand, out of the back of the hand for the right
  hand), -Z through the fist's tube from little finger to thumb, +Y = Z x X (from the fingers towards the
  wrist). In SMPL axes after conversion, the grip's +Y still points to the wrist and its +Z to the thumb,
  so the wrist's axes (the SMPL T-pose: +X along the left arm, +Y the back of the hand, +Z the thumb) are the
  grip's turned by -90 degrees (left) / +90 degrees (right) about its Z. The wrist joint is about 7 cm from
  the fist's centroid towards the forearm and 3 cm towards the back of the hand (palm length about 11 cm,
  wrist about 4 cm thick): ``t_O = (+0.03, 0.07, 0)`` (left), ``(-0.03, 0.07, 0)`` (right), in grip axes.

Set all three to the identity (:meth:`TrackerOffsets.identity`) for poses that already are SMPL joints
(what AvatarPoser, AGRoL and this package train on), or load your own (:meth:`TrackerOffsets.from_dict`,
``hmd stream --offsets FILE.json``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from hmdlib.geometry import se3, so3
from hmdlib.headset.conventions import pose_from_position_quaternion
from hmdlib.headset.errors import HeadsetInputError

Tensor = torch.Tensor

__all__ = ["TrackerOffsets", "DEFAULT_OFFSETS", "TRACKERS"]

TRACKERS = ("head", "left", "right")
"""The three trackers of a headset, in the order of the model's input (SMPL joints 15, 20, 21)."""


def _rz(angle_deg: float) -> Tensor:
    return so3.exp(torch.tensor([0.0, 0.0, math.radians(angle_deg)], dtype=torch.float64))


@dataclass(frozen=True)
class TrackerOffsets:
    """The joint's pose in its tracker's frame (SMPL axes) for the head, left and right trackers: [4, 4] each,
    float64. ``stacked()`` is [3, 4, 4] in :data:`TRACKERS` order."""

    head: Tensor
    left: Tensor
    right: Tensor

    def __post_init__(self):
        for name in TRACKERS:
            T = getattr(self, name)
            if not isinstance(T, torch.Tensor) or tuple(T.shape) != (4, 4):
                raise HeadsetInputError(f"TrackerOffsets.{name} must be a [4, 4] tensor")
            R = T[:3, :3].double()
            eye = torch.eye(3, dtype=torch.float64)
            if not torch.isfinite(T).all() or (R.T @ R - eye).abs().max() > 1e-6 or torch.det(R) < 0:
                raise HeadsetInputError(
                    f"TrackerOffsets.{name}: not a rigid motion (rotation block not in SO(3))"
                )

    @classmethod
    def identity(cls) -> TrackerOffsets:
        """No offsets: the trackers are the SMPL joints."""
        eye = torch.eye(4, dtype=torch.float64)
        return cls(eye.clone(), eye.clone(), eye.clone())

    @classmethod
    def default(cls) -> TrackerOffsets:
        """The module docstring's estimates (headset centre eye, OpenXR grip poses)."""
        return cls(
            se3.from_rotation_translation(torch.eye(3, dtype=torch.float64), _vec(0.0, -0.05, -0.09)),
            se3.from_rotation_translation(_rz(-90.0), _vec(0.03, 0.07, 0.0)),
            se3.from_rotation_translation(_rz(90.0), _vec(-0.03, 0.07, 0.0)),
        )

    @classmethod
    def from_dict(cls, data: dict, origin: str = "offsets") -> TrackerOffsets:
        """From ``{"head": {"position": [x, y, z], "quaternion": [x, y, z, w]}, "left": ..., "right": ...}``
        (metres, SMPL axes, the joint in the tracker's frame); a tracker left out keeps its default."""
        if not isinstance(data, dict):
            raise HeadsetInputError(f"{origin}: expected a JSON object with keys {', '.join(TRACKERS)}")
        unknown = sorted(set(data) - set(TRACKERS))
        if unknown:
            raise HeadsetInputError(f"{origin}: unknown trackers {unknown}; known: {', '.join(TRACKERS)}")
        base = cls.default()
        out = {}
        for name in TRACKERS:
            entry = data.get(name)
            if entry is None:
                out[name] = getattr(base, name)
                continue
            if not isinstance(entry, dict) or set(entry) - {"position", "quaternion"}:
                raise HeadsetInputError(f"{origin}: {name} must be {{'position': [3], 'quaternion': [4]}}")
            p = torch.tensor(entry.get("position", [0.0, 0.0, 0.0]), dtype=torch.float64)
            q = torch.tensor(entry.get("quaternion", [0.0, 0.0, 0.0, 1.0]), dtype=torch.float64)
            out[name] = pose_from_position_quaternion(p, q, f"{origin}: {name}")
        return cls(**out)

    @classmethod
    def from_json(cls, path: str | Path) -> TrackerOffsets:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise HeadsetInputError(f"{path}: cannot read the offsets ({exc})") from None
        return cls.from_dict(data, str(path))

    def to_dict(self) -> dict:
        out = {}
        for name in TRACKERS:
            T = getattr(self, name)
            out[name] = {
                "position": [float(v) for v in T[:3, 3]],
                "quaternion": [float(v) for v in so3.matrix_to_quaternion(T[:3, :3])],
            }
        return out

    def stacked(self, dtype=torch.float64, device=None) -> Tensor:
        return torch.stack([self.head, self.left, self.right]).to(dtype=dtype, device=device)

    def tracker_to_joint(self, trackers: Tensor) -> Tensor:
        """Tracker poses [..., 3, 4, 4] (SMPL axes; head, left, right) -> joint poses ``T @ O`` [..., 3, 4, 4]."""
        return trackers @ self.stacked(trackers.dtype, trackers.device)

    def joint_to_tracker(self, joints: Tensor) -> Tensor:
        """Inverse of :meth:`tracker_to_joint`: ``T_joint @ O^-1``. [..., 3, 4, 4] -> [..., 3, 4, 4]"""
        return joints @ se3.inverse(self.stacked(joints.dtype, joints.device))


def _vec(*values: float) -> Tensor:
    return torch.tensor(values, dtype=torch.float64)


DEFAULT_OFFSETS = TrackerOffsets.default()
"""The default offsets (module docstring)."""
