"""Forward kinematics ``x = G(Omega)`` of the SMPL-22 body and its inverse.

Local rotations ``Omega_j`` are parent-relative: the global pose of joint j is

    T_j = T_parent(j) @ [[Omega_j, o_j], [0, 1]],    o_j = rest_j - rest_parent(j),
    T_0 = [[Omega_0, root_position], [0, 1]],

so the rest pose (all Omega_j = I, root at rest_0) reproduces the rest joints, and the global rotation of
joint j is ``R_j = R_parent(j) Omega_j``. The root position is the world position of the pelvis joint
(for SMPL/AMASS, ``trans + J_0``).
"""

from __future__ import annotations

import torch

from hmdlib.errors import MotionDataError
from hmdlib.geometry import se3
from hmdlib.skeleton.smpl22 import Skeleton

Tensor = torch.Tensor

__all__ = ["forward_kinematics", "forward_kinematics_naive", "global_to_local_rotations"]


def _check(local_rotations: Tensor, skeleton: Skeleton, name: str = "local_rotations") -> None:
    if not isinstance(local_rotations, torch.Tensor):
        raise MotionDataError(f"{name} must be a torch.Tensor, got {type(local_rotations).__name__}")
    if local_rotations.ndim < 3 or local_rotations.shape[-3:] != (skeleton.num_joints, 3, 3):
        raise MotionDataError(
            f"{name} must have shape [..., {skeleton.num_joints}, 3, 3], got {tuple(local_rotations.shape)}"
        )


def _root(root_position: Tensor | None, offsets: Tensor, batch: torch.Size) -> Tensor:
    if root_position is None:
        return offsets[0].expand(*batch, 3)
    if root_position.shape[-1:] != (3,):
        raise MotionDataError(f"root_position must have shape [..., 3], got {tuple(root_position.shape)}")
    try:
        return root_position.to(offsets.dtype).expand(*batch, 3)
    except RuntimeError:
        raise MotionDataError(
            f"root_position of shape {tuple(root_position.shape)} does not broadcast to the batch shape "
            f"{tuple(batch)} of local_rotations"
        ) from None


def forward_kinematics(
    local_rotations: Tensor, root_position: Tensor | None = None, skeleton: Skeleton | None = None
) -> Tensor:
    """Global SE(3) poses of all joints, batched over leading dimensions.

    Composes rotations and translations separately, ``R_j = R_p Omega_j`` and ``t_j = t_p + R_p o_j``,
    joint by joint on contiguous ``[..., 3, 3]`` slices, and builds the 4x4 matrices once at the end. On CPU
    this is 2-4x faster than 4x4 products (:func:`forward_kinematics_naive`) and faster than batching the
    tree by depth level, whose gathers and scatters cost more than the 14 saved products (see
    ``benchmarks/bench_geometry.py`` and docs/geometry.md).

    local_rotations: shape=[..., 22, 3, 3]; root_position: shape=[..., 3] broadcastable to the batch
    (default: the rest pelvis) -> shape=[..., 22, 4, 4]. Raises :class:`~hmdlib.errors.MotionDataError`
    on wrong shapes.
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(local_rotations, skeleton)
    batch = local_rotations.shape[:-3]
    offsets = skeleton.offsets.to(dtype=local_rotations.dtype, device=local_rotations.device)
    rotations: list[Tensor] = []
    translations: list[Tensor] = []
    for j, p in enumerate(skeleton.parents):
        omega = local_rotations[..., j, :, :]
        if p < 0:
            rotations.append(omega)
            translations.append(_root(root_position, offsets, batch))
        else:
            R_p = rotations[p]
            rotations.append(R_p @ omega)
            translations.append(translations[p] + R_p @ offsets[j])
    return se3.from_rotation_translation(torch.stack(rotations, -3), torch.stack(translations, -2))


def forward_kinematics_naive(
    local_rotations: Tensor, root_position: Tensor | None = None, skeleton: Skeleton | None = None
) -> Tensor:
    """Reference implementation: one 4x4 product ``T_parent @ [[Omega_j, o_j], [0, 1]]`` per joint.

    For tests and benchmarks. Same shapes and errors as :func:`forward_kinematics`.
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(local_rotations, skeleton)
    offsets = skeleton.offsets.to(local_rotations)
    batch = local_rotations.shape[:-3]
    globals_ = []
    for j, p in enumerate(skeleton.parents):
        o = _root(root_position, offsets, batch) if j == 0 else offsets[j].expand(*batch, 3)
        T = se3.from_rotation_translation(local_rotations[..., j, :, :], o)
        globals_.append(T if p < 0 else globals_[p] @ T)
    return torch.stack(globals_, -3)


def global_to_local_rotations(global_rotations: Tensor, skeleton: Skeleton | None = None) -> Tensor:
    """Inverse of the rotation part of FK: ``Omega_j = R_parent(j)^T R_j`` (``Omega_0 = R_0``).

    global_rotations: shape=[..., 22, 3, 3] -> shape=[..., 22, 3, 3]
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(global_rotations, skeleton, "global_rotations")
    parents = [max(p, 0) for p in skeleton.parents]
    parent_R = global_rotations[..., parents, :, :].clone()
    parent_R[..., 0, :, :] = torch.eye(3, dtype=global_rotations.dtype, device=global_rotations.device)
    return parent_R.transpose(-1, -2) @ global_rotations
