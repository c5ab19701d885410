"""The validity mask of the headset input: which of head, left wrist, right wrist are tracked in a frame.

A model built with ``input_mask = true`` (:class:`~hmdlib.training.RunConfig`) reads, per frame, the 36
features of head and hands **with the features of every untracked joint set to zero**, followed by the
three validity flags (1 tracked, 0 lost)::

    f_mask(x_t) = [v_h f_h, v_l f_l, v_r f_r, v_h, v_l, v_r]        39 numbers, f_j = [t_j (3), R_j (9)]

so that a lost hand is a fixed, recognisable input whatever its stale or garbage values were (NaN, zeros,
its last pose). The zero features are those of the all-zero 4x4 "pose", which is how the streaming paths
and the ONNX graph store an untracked joint in their history: its ``[3, 3]`` entry (1 for a pose) is the
flag. A model without the mask takes the 36 features and cannot tell a lost hand from a tracked one: lost
hands are then held at their last valid pose (:func:`hmdlib.headset.calibration.hold_last_valid`).

The head is always tracked in training (the canonical frame of every window is the newest head pose's), so
a masked model, like any other, needs a valid head in the newest frame.

Validity is a bool tensor ``[..., 3]`` (head, left wrist, right wrist); a batch carries it as ``validity``
``[B, L, 3]`` (:func:`with_validity`), a batch without it is fully tracked.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

__all__ = [
    "VALIDITY_DIM",
    "mask_features",
    "with_validity",
    "ValidityBatch",
    "batch_validity",
    "hold_last_valid_poses",
]

VALIDITY_DIM = 3
"""Flags per frame: head, left wrist, right wrist."""


def mask_features(features: Tensor, valid: Tensor | None) -> Tensor:
    """Head and hands features with the untracked joints zeroed and the flags appended.

    features: [..., 3, 12]; valid: [..., 3] bool (broadcast), None for all tracked -> [..., 39]. The
    features of an untracked joint are never read (NaN or inf there give zeros, not NaN).
    """
    if valid is None:
        valid = torch.ones(features.shape[:-1], dtype=torch.bool, device=features.device)
    valid = valid.to(torch.bool)
    zeroed = torch.where(valid[..., None], features, torch.zeros((), dtype=features.dtype))
    flags = valid.to(features.dtype).expand(zeroed.shape[:-1])
    return torch.cat([zeroed.flatten(-2), flags], -1)


class ValidityBatch:
    """A window batch with a validity mask: every attribute of ``batch`` plus ``validity`` [B, L, 3]."""

    def __init__(self, batch, validity: Tensor):
        self._batch = batch
        self.validity = validity

    def __getattr__(self, name):
        return getattr(self._batch, name)

    def to(self, device) -> ValidityBatch:
        return ValidityBatch(self._batch.to(device), self.validity.to(device))


def with_validity(batch, validity: Tensor) -> ValidityBatch:
    """``batch`` (a ``WindowBatch``, global poses [B, L, 22, 4, 4]) with ``validity`` [B, L, 3] bool.

    Raises ValueError naming ``validity`` for a wrong shape or dtype, or a head not tracked in the last frame.
    """
    B, L = batch.global_poses.shape[:2]
    if not isinstance(validity, Tensor) or validity.dtype != torch.bool:
        raise ValueError(f"validity must be a bool tensor [B, L, 3], got {_describe(validity)}")
    if tuple(validity.shape) != (B, L, VALIDITY_DIM):
        raise ValueError(
            f"validity must have shape [B, L, 3] = {[B, L, VALIDITY_DIM]} (head, left, right per frame), "
            f"got {list(validity.shape)}"
        )
    if not bool(validity[:, -1, 0].all()):
        raise ValueError("validity: the head must be tracked in the last frame of every window")
    return ValidityBatch(batch, validity.to(batch.global_poses.device))


def batch_validity(batch) -> Tensor | None:
    """The batch's ``validity`` [B, L, 3], or None (all tracked)."""
    return getattr(batch, "validity", None)


def _describe(x) -> str:
    if isinstance(x, Tensor):
        return f"a {str(x.dtype).removeprefix('torch.')} tensor of shape {list(x.shape)}"
    return type(x).__name__


def hold_last_valid_poses(poses: Tensor, valid: Tensor) -> Tensor:
    """Each untracked pose replaced by the last tracked pose of its joint ("hold the last pose").

    poses: [..., M, K, 4, 4] over M frames; valid: [..., M, K] bool. Before a joint's first tracked frame
    its first tracked pose is used; a joint never tracked keeps its values (the caller decides whether that
    is an error). -> [..., M, K, 4, 4]
    """
    valid = valid.to(torch.bool)
    M = valid.shape[-2]
    frames = torch.arange(M, device=valid.device).reshape(M, 1)
    last = torch.cummax(torch.where(valid, frames, torch.zeros((), dtype=torch.long)), dim=-2).values
    first = torch.where(valid, frames, torch.full((), M, dtype=torch.long)).amin(-2, keepdim=True)
    index = torch.maximum(last, first.clamp(max=M - 1))  # [..., M, K]
    index = torch.where(valid.any(-2, keepdim=True), index, frames.expand_as(index))
    return torch.take_along_dim(poses, index[..., None, None], dim=-4)
