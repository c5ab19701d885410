"""The body parts that per-part metrics report (interval coverage, smoothness, spread against error).

Joint indices are SMPL-22's (README "joint order"), from :mod:`hmdlib.skeleton`:

* ``legs``: hips, knees, ankles, feet (:data:`~hmdlib.skeleton.LEGS`, 8 joints), the part a headset
  determines least;
* ``upper_body``: spine, neck, head, collars, arms (:data:`~hmdlib.skeleton.UPPER_BODY`, 13 joints; it
  contains the observed head and wrists);
* ``head_and_hands``: the three observed joints (:data:`~hmdlib.skeleton.HEAD_AND_HANDS`), which a good
  model keeps where they were observed;
* ``all``: the 22 joints (the pelvis belongs to no other part).

:func:`joint_positions` is the input both per-part metrics accept: global SE(3) poses ``(..., J, 4, 4)`` or
their positions ``(..., J, 3)``, in metres.
"""

from __future__ import annotations

import torch

from hmdlib.geometry import se3
from hmdlib.skeleton import HEAD_AND_HANDS, LEGS, NUM_JOINTS, UPPER_BODY

__all__ = ["BODY_PARTS", "ALL_JOINTS", "PARTS_AND_ALL", "joint_positions", "mean_by_body_part"]

BODY_PARTS: dict[str, tuple[int, ...]] = {
    "legs": tuple(LEGS),
    "upper_body": tuple(UPPER_BODY),
    "head_and_hands": tuple(HEAD_AND_HANDS),
}
"""The three named joint groups (legs, upper body, head and hands)."""

ALL_JOINTS: tuple[int, ...] = tuple(range(NUM_JOINTS))

PARTS_AND_ALL: dict[str, tuple[int, ...]] = {**BODY_PARTS, "all": ALL_JOINTS}
""":data:`BODY_PARTS` and ``"all"`` (the 22 joints), in the order the tables print them."""


def mean_by_body_part(per_joint: torch.Tensor) -> dict[str, float]:
    """Plain mean of a per-joint quantity over every leading entry and the joints of each part.

    per_joint: shape=[..., 22] -> {part: float} for the parts of :data:`PARTS_AND_ALL`.
    """
    if per_joint.ndim < 1 or per_joint.shape[-1] != NUM_JOINTS:
        raise ValueError(f"per_joint must have shape (..., {NUM_JOINTS}), got {tuple(per_joint.shape)}")
    x = per_joint.to(torch.float64)
    return {part: float(x[..., list(joints)].mean()) for part, joints in PARTS_AND_ALL.items()}


def joint_positions(x: torch.Tensor, name: str = "poses") -> torch.Tensor:
    """(..., J, 4, 4) poses -> (..., J, 3) translations; (..., J, 3) positions pass through.

    Raises TypeError / ValueError naming ``name`` for a non-tensor, another shape, no entries, or NaN / inf.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim >= 3 and x.shape[-2:] == (4, 4):
        p = se3.translation(x)
    elif x.ndim >= 2 and x.shape[-1] == 3:
        p = x
    else:
        raise ValueError(f"{name} must have shape (..., J, 4, 4) or (..., J, 3), got {tuple(x.shape)}")
    if p.numel() == 0:
        raise ValueError(f"{name} is empty (shape {tuple(x.shape)}): nothing to score")
    if not torch.isfinite(p).all():
        raise ValueError(f"{name} contains NaN or inf")
    return p
