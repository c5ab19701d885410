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

from hmdlib.geometry import se3
from hmdlib.skeleton.smpl22 import Skeleton

Tensor = torch.Tensor

__all__ = ["forward_kinematics", "forward_kinematics_naive", "global_to_local_rotations"]


def _check(local_rotations: Tensor, skeleton: Skeleton) -> None:
    if local_rotations.shape[-3:] != (skeleton.num_joints, 3, 3):
        raise ValueError(
            f"local_rotations must have shape [..., {skeleton.num_joints}, 3, 3], got {tuple(local_rotations.shape)}"
        )


def forward_kinematics(
    local_rotations: Tensor, root_position: Tensor | None = None, skeleton: Skeleton | None = None
) -> Tensor:
    """Global SE(3) poses of all joints, batched over leading dimensions.

    Walks the tree one depth level at a time (8 batched matmuls for SMPL-22 instead of 22).

    local_rotations: shape=[..., 22, 3, 3]; root_position: shape=[..., 3] (default: the rest pelvis)
    -> shape=[..., 22, 4, 4]
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(local_rotations, skeleton)
    dtype, device = local_rotations.dtype, local_rotations.device
    batch = local_rotations.shape[:-3]
    offsets = skeleton.offsets.to(dtype=dtype, device=device).expand(*batch, -1, 3)
    if root_position is not None:
        offsets = offsets.clone()
        offsets[..., 0, :] = root_position.expand(*batch, 3)
    local = se3.from_rotation_translation(local_rotations, offsets)  # [..., J, 4, 4]
    parents = torch.tensor([max(p, 0) for p in skeleton.parents], device=device)
    out = local.clone()
    for level in skeleton.levels[1:]:
        idx = torch.tensor(level, device=device)
        out[..., idx, :, :] = out[..., parents[idx], :, :] @ local[..., idx, :, :]
    return out


def forward_kinematics_naive(
    local_rotations: Tensor, root_position: Tensor | None = None, skeleton: Skeleton | None = None
) -> Tensor:
    """Reference implementation: one joint at a time, for tests and benchmarks. Same shapes as above."""
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(local_rotations, skeleton)
    offsets = skeleton.offsets.to(local_rotations)
    batch = local_rotations.shape[:-3]
    globals_ = []
    for j, p in enumerate(skeleton.parents):
        o = offsets[j].expand(*batch, 3)
        if j == 0 and root_position is not None:
            o = root_position.expand(*batch, 3)
        T = se3.from_rotation_translation(local_rotations[..., j, :, :], o)
        globals_.append(T if p < 0 else globals_[p] @ T)
    return torch.stack(globals_, -3)


def global_to_local_rotations(global_rotations: Tensor, skeleton: Skeleton | None = None) -> Tensor:
    """Inverse of the rotation part of FK: ``Omega_j = R_parent(j)^T R_j`` (``Omega_0 = R_0``).

    global_rotations: shape=[..., 22, 3, 3] -> shape=[..., 22, 3, 3]
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    _check(global_rotations, skeleton)
    parents = [max(p, 0) for p in skeleton.parents]
    parent_R = global_rotations[..., parents, :, :].clone()
    parent_R[..., 0, :, :] = torch.eye(3, dtype=global_rotations.dtype, device=global_rotations.device)
    return parent_R.transpose(-1, -2) @ global_rotations
