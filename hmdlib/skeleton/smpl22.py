"""The SMPL body skeleton: 22 joints, their order, parents, named index sets and mean-shape rest joints.

Frame and units: SMPL's body frame, **Y up, +Z forward (facing direction), +X the body's left**, metres.
The rest joints are those of the SMPL neutral model with betas = 0 (the same numbers as ``J[:22]`` of
``smpl_neutral_nobetas_J.npz``). Users with SMPL model files can build a :class:`Skeleton` from their own
rest joints (e.g. for a body shape) with :meth:`Skeleton.from_rest_joints` or :func:`load_rest_joints`.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hmdlib.errors import MotionDataError

__all__ = [
    "NUM_JOINTS",
    "JOINT_NAMES",
    "PARENTS",
    "REST_JOINTS",
    "PELVIS",
    "HEAD",
    "LEFT_WRIST",
    "RIGHT_WRIST",
    "HANDS",
    "HEAD_AND_HANDS",
    "LEGS",
    "LOWER_BODY",
    "UPPER_BODY",
    "LEFT_FOOT",
    "RIGHT_FOOT",
    "LEFT_ANKLE",
    "RIGHT_ANKLE",
    "FEET",
    "Skeleton",
    "load_rest_joints",
    "joint_index",
]

NUM_JOINTS = 22

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)  # fmt: skip

PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)

REST_JOINTS = np.array(
    [
        [-0.001795, -0.223333, 0.028219],  # pelvis
        [0.067725, -0.314740, 0.021404],  # left_hip
        [-0.069466, -0.313855, 0.023899],  # right_hip
        [-0.004328, -0.114370, 0.001523],  # spine1
        [0.102001, -0.689938, 0.016908],  # left_knee
        [-0.107756, -0.696424, 0.015049],  # right_knee
        [0.001159, 0.020810, 0.002615],  # spine2
        [0.088406, -1.087899, -0.026785],  # left_ankle
        [-0.091982, -1.094839, -0.027263],  # right_ankle
        [0.002616, 0.073732, 0.028040],  # spine3
        [0.114764, -1.143690, 0.092503],  # left_foot
        [-0.117354, -1.142983, 0.096085],  # right_foot
        [-0.000162, 0.287603, -0.014817],  # neck
        [0.081461, 0.195482, -0.006050],  # left_collar
        [-0.079143, 0.192565, -0.010575],  # right_collar
        [0.004990, 0.352572, 0.036532],  # head
        [0.172438, 0.225951, -0.014918],  # left_shoulder
        [-0.175155, 0.225116, -0.019719],  # right_shoulder
        [0.432050, 0.213179, -0.042374],  # left_elbow
        [-0.428897, 0.211787, -0.041119],  # right_elbow
        [0.681284, 0.222165, -0.043545],  # left_wrist
        [-0.684195, 0.219560, -0.046679],  # right_wrist
    ],
    dtype=np.float64,
)
"""Mean-shape (betas = 0) SMPL neutral rest joints, shape (22, 3), metres, SMPL body frame."""


def joint_index(name: str) -> int:
    """Index of a joint by its SMPL name, e.g. ``joint_index("head") == 15``."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise MotionDataError(
            f"unknown SMPL joint {name!r}; known joints: {', '.join(JOINT_NAMES)}"
        ) from None


PELVIS = 0
HEAD = 15
LEFT_WRIST, RIGHT_WRIST = 20, 21
HANDS = (LEFT_WRIST, RIGHT_WRIST)
HEAD_AND_HANDS = (HEAD, LEFT_WRIST, RIGHT_WRIST)
"""What a headset observes: the head and both hands (wrists), in this order."""
LEFT_ANKLE, RIGHT_ANKLE = 7, 8
LEFT_FOOT, RIGHT_FOOT = 10, 11
FEET = (LEFT_FOOT, RIGHT_FOOT)
LEGS = (1, 2, 4, 5, 7, 8, 10, 11)
"""Hips, knees, ankles and feet: the paper's "legs" joint set for Eqs. (8)-(12)."""
LOWER_BODY = (0, *LEGS)
"""Pelvis and legs (AvatarPoser's lower body)."""
UPPER_BODY = tuple(j for j in range(NUM_JOINTS) if j not in LOWER_BODY)
"""Spine, neck, head, collars, arms (AvatarPoser's upper body)."""


def _depth_levels(parents: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    depth = []
    for p in parents:
        depth.append(0 if p < 0 else depth[p] + 1)
    return tuple(tuple(j for j in range(len(parents)) if depth[j] == d) for d in range(max(depth) + 1))


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree: parents, rest joint positions (metres) and the bone offsets they imply.

    rest_joints: shape=[22, 3] float64; offsets[j] = rest_joints[j] - rest_joints[parents[j]]
    (offsets[0] = rest_joints[0], the pelvis position in the rest pose).
    """

    rest_joints: torch.Tensor
    parents: tuple[int, ...] = PARENTS
    joint_names: tuple[str, ...] = JOINT_NAMES

    def __post_init__(self):
        n = len(self.parents)
        if tuple(self.rest_joints.shape) != (n, 3):
            raise MotionDataError(
                f"rest_joints must have shape ({n}, 3), got {tuple(self.rest_joints.shape)}"
            )
        if len(self.joint_names) != n:
            raise MotionDataError(f"joint_names has {len(self.joint_names)} names for {n} joints")
        if self.parents[0] >= 0 or any(not (0 <= p < j) for j, p in enumerate(self.parents) if j > 0):
            raise MotionDataError(
                f"parents must be -1 for the root and list every parent before its children, got {self.parents}"
            )
        if not torch.isfinite(self.rest_joints).all():
            raise MotionDataError("rest_joints contain NaN or inf")

    @classmethod
    def smpl_mean(cls) -> Skeleton:
        """The SMPL neutral mean-shape skeleton (the default everywhere)."""
        return cls(torch.as_tensor(REST_JOINTS))

    @classmethod
    def from_rest_joints(cls, rest_joints) -> Skeleton:
        """A skeleton with the SMPL topology and the given rest joints, shape (22, 3) in metres."""
        return cls(torch.as_tensor(np.array(rest_joints, dtype=np.float64)))

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def offsets(self) -> torch.Tensor:
        """Bone offsets ``rest_j - rest_parent(j)`` (row 0: the rest pelvis), shape=[22, 3] float64."""
        parent_pos = self.rest_joints[[max(p, 0) for p in self.parents]]
        off = self.rest_joints - parent_pos
        off[0] = self.rest_joints[0]
        return off

    @property
    def levels(self) -> tuple[tuple[int, ...], ...]:
        """Joints grouped by depth in the tree, root first; each level depends only on the previous ones."""
        return _depth_levels(self.parents)

    def children(self, j: int) -> tuple[int, ...]:
        return tuple(c for c, p in enumerate(self.parents) if p == j)


def load_rest_joints(path: str | Path) -> Skeleton:
    """Read rest joints from an ``.npz`` with key ``J`` (SMPL/SMPL-H joint regressor output, metres).

    The first 22 rows are used. Raises :class:`~hmdlib.errors.MotionDataError` naming the file when it
    cannot be read or the key or shape is wrong.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = sorted(data.keys())
            J = np.asarray(data["J"], dtype=np.float64) if "J" in keys else None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise MotionDataError(f"{path}: cannot read as .npz ({exc})") from exc
    if J is None:
        raise MotionDataError(f"{path}: no key 'J' (found {keys})")
    if J.ndim != 2 or J.shape[0] < NUM_JOINTS or J.shape[1] != 3:
        raise MotionDataError(f"{path}: 'J' must have shape (>=22, 3), got {J.shape}")
    if not np.isfinite(J[:NUM_JOINTS]).all():
        raise MotionDataError(f"{path}: 'J' contains NaN or inf")
    return Skeleton.from_rest_joints(J[:NUM_JOINTS])
