"""Device coordinate conventions and the change of basis into hmdlib's SMPL frame.

hmdlib's frame (README "Conventions"): right-handed, **Y up, +Z the body's forward, +X the body's left**,
metres. A tracked pose from a device is a position ``p`` and a rotation ``R`` (a unit quaternion
``(x, y, z, w)`` or the 3x3 block of a 4x4 matrix) that maps the tracker's local axes to the device's
world axes, in the device's own convention:

| convention | handedness | up | forward | right | quaternion order | basis change ``S`` (device -> SMPL) |
|---|---|---|---|---|---|---|
| ``"openxr"`` (``XrPosef``) | right | +Y | -Z | +X | ``XrQuaternionf`` (x, y, z, w) | ``diag(-1, 1, -1)``, det +1 (a half turn about Y) |
| ``"unity"`` (``Vector3``, ``Quaternion``) | left | +Y | +Z | +X | ``Quaternion`` (x, y, z, w) | ``diag(-1, 1, 1)``, det -1 (a mirror) |
| ``"hmdlib"`` (SMPL) | right | +Y | +Z | -X | (x, y, z, w), as roma | identity |

The same ``S`` maps the world axes *and* the tracker's local axes (a headset's view axes follow its
convention: OpenXR looks along local -Z with +X to the right, Unity along local +Z with +X to the right),
so the conversion is the conjugation

    p' = S p,        R' = S R S^T        (S R S for the diagonal S here),        T' = M T M^T,  M = [[S, 0], [0, 1]].

For a reflection (``det S = -1``, Unity) ``R'`` is still a proper rotation (``det R' = det R``): the mirror
is applied on both sides. In quaternion form Unity's ``(x, y, z, w)`` becomes ``(x, -y, -z, w)``, OpenXR's
``(-x, y, -z, w)``; we go through matrices (:func:`hmdlib.geometry.so3.quaternion_to_matrix`, roma), the
package's one quaternion converter. The body's left is the device's -X in both device conventions, so a
left controller ends up on the SMPL +X side, where joint 20 (left wrist) is.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hmdlib.errors import ConfigError
from hmdlib.geometry import se3, so3
from hmdlib.headset.errors import HeadsetInputError

Tensor = torch.Tensor

__all__ = [
    "DeviceConvention",
    "CONVENTIONS",
    "QUATERNION_TOLERANCE",
    "get_convention",
    "pose_from_position_quaternion",
    "pose_to_position_quaternion",
    "device_to_smpl",
    "smpl_to_device",
]

QUATERNION_TOLERANCE = 1e-3
"""A quaternion is accepted when ``| |q| - 1 | <=`` this (then normalised): float32 round-off and a log
written with 5 decimals are far inside it; a quaternion that is not a rotation at all is far outside."""


@dataclass(frozen=True)
class DeviceConvention:
    """A device's coordinate convention: ``basis`` is ``S`` (device coordinates -> SMPL coordinates), a
    signed permutation with ``S = S^T``; ``handedness`` is ``"right"`` or ``"left"``."""

    name: str
    handedness: str
    up: str
    forward: str
    basis: tuple[float, float, float]
    description: str

    def matrix(self, dtype=torch.float64, device=None) -> Tensor:
        """``M = [[S, 0], [0, 1]]``, shape [4, 4] (``M = M^T = M^-1``)."""
        return torch.diag(torch.tensor([*self.basis, 1.0], dtype=dtype, device=device))

    @property
    def determinant(self) -> float:
        b = self.basis
        return b[0] * b[1] * b[2]


CONVENTIONS: dict[str, DeviceConvention] = {
    "openxr": DeviceConvention(
        "openxr", "right", "+Y", "-Z", (-1.0, 1.0, -1.0),
        "OpenXR XrPosef (and WebXR, SteamVR/OpenVR): right-handed, Y up, -Z forward, +X right; "
        "XrQuaternionf (x, y, z, w)",
    ),
    "unity": DeviceConvention(
        "unity", "left", "+Y", "+Z", (-1.0, 1.0, 1.0),
        "Unity (XR Input devicePosition/deviceRotation, Transform): left-handed, Y up, +Z forward, +X right; "
        "Quaternion (x, y, z, w)",
    ),
    "hmdlib": DeviceConvention(
        "hmdlib", "right", "+Y", "+Z", (1.0, 1.0, 1.0),
        "hmdlib's SMPL frame: right-handed, Y up, +Z forward, +X the body's left; quaternion (x, y, z, w)",
    ),
}  # fmt: skip


def get_convention(name: str | DeviceConvention) -> DeviceConvention:
    """The convention called ``name`` (case-insensitive; ``"smpl"`` is ``"hmdlib"``). Raises ConfigError."""
    if isinstance(name, DeviceConvention):
        return name
    key = str(name).strip().lower()
    key = "hmdlib" if key == "smpl" else key
    if key not in CONVENTIONS:
        raise ConfigError(f"unknown headset convention {name!r}; choose from {', '.join(CONVENTIONS)}")
    return CONVENTIONS[key]


def _check_last(x, size: int, what: str) -> Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim < 1 or x.shape[-1] != size:
        raise HeadsetInputError(f"{what} must have shape [..., {size}], got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.double()
    return x


def pose_from_position_quaternion(
    position, quaternion, what: str = "pose", tolerance: float = QUATERNION_TOLERANCE
) -> Tensor:
    """4x4 poses from positions and unit quaternions ``(x, y, z, w)``, in the same (any) convention.

    position: [..., 3]; quaternion: [..., 4], ``(x, y, z, w)``, unit within ``tolerance`` (then normalised);
    -> [..., 4, 4] in the dtype of ``position`` (float64 for non-tensors). Raises
    :class:`~hmdlib.headset.errors.HeadsetInputError` naming ``what`` for a wrong shape, NaN/inf or a
    quaternion that is not unit.
    """
    p = _check_last(position, 3, f"{what}: position")
    q = _check_last(quaternion, 4, f"{what}: quaternion").to(p.dtype)
    try:
        batch = torch.broadcast_shapes(p.shape[:-1], q.shape[:-1])
    except RuntimeError:
        raise HeadsetInputError(
            f"{what}: position {tuple(p.shape)} and quaternion {tuple(q.shape)} do not broadcast"
        ) from None
    if not (torch.isfinite(p).all() and torch.isfinite(q).all()):
        raise HeadsetInputError(f"{what}: NaN or inf in a position or quaternion")
    norm = q.norm(dim=-1, keepdim=True)
    bad = (norm - 1).abs() > tolerance
    if bad.any():
        k = tuple(int(i) for i in torch.nonzero(bad[..., 0])[0])
        raise HeadsetInputError(
            f"{what}: quaternion {q[k].tolist()} at index {k} has norm {float(norm[k]):.6f}, not 1 within "
            f"{tolerance:g} (order (x, y, z, w))"
        )
    R = so3.quaternion_to_matrix(q / norm)
    return se3.from_rotation_translation(R.expand(*batch, 3, 3), p.expand(*batch, 3))


def pose_to_position_quaternion(T: Tensor) -> tuple[Tensor, Tensor]:
    """Positions [..., 3] and unit quaternions ``(x, y, z, w)``, ``w >= 0`` [..., 4] of poses [..., 4, 4]."""
    T = _check_pose(T, "pose")
    return se3.translation(T).clone(), so3.matrix_to_quaternion(se3.rotation(T))


def _check_pose(T, what: str) -> Tensor:
    if not isinstance(T, torch.Tensor):
        T = torch.as_tensor(T, dtype=torch.float64)
    if T.ndim < 2 or tuple(T.shape[-2:]) != (4, 4):
        raise HeadsetInputError(f"{what} must have shape [..., 4, 4], got {tuple(T.shape)}")
    return T


def device_to_smpl(T: Tensor, convention: str | DeviceConvention) -> Tensor:
    """Poses in a device convention -> hmdlib's SMPL frame: ``M T M`` (module docstring).

    T: [..., 4, 4] (world <- tracker, device axes on both sides) -> [..., 4, 4]
    """
    T = _check_pose(T, "device_to_smpl: poses")
    M = get_convention(convention).matrix(T.dtype, T.device)
    return M @ T @ M


def smpl_to_device(T: Tensor, convention: str | DeviceConvention) -> Tensor:
    """Inverse of :func:`device_to_smpl` (the same conjugation: ``M = M^-1``). [..., 4, 4] -> [..., 4, 4]"""
    T = _check_pose(T, "smpl_to_device: poses")
    M = get_convention(convention).matrix(T.dtype, T.device)
    return M @ T @ M
