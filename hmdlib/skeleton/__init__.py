"""The SMPL-22 skeleton and its forward kinematics (the package's one FK, :mod:`hmdlib.skeleton.kinematics`)."""

from hmdlib.skeleton.kinematics import (
    LevelKinematics,
    forward_kinematics,
    forward_kinematics_naive,
    global_to_local_rotations,
)
from hmdlib.skeleton.smpl22 import (
    FEET,
    HANDS,
    HEAD,
    HEAD_AND_HANDS,
    JOINT_NAMES,
    LEGS,
    LOWER_BODY,
    NUM_JOINTS,
    PARENTS,
    PELVIS,
    REST_JOINTS,
    UPPER_BODY,
    Skeleton,
    joint_index,
    load_rest_joints,
)

__all__ = [
    "LevelKinematics",
    "forward_kinematics",
    "forward_kinematics_naive",
    "global_to_local_rotations",
    "FEET",
    "HANDS",
    "HEAD",
    "HEAD_AND_HANDS",
    "JOINT_NAMES",
    "LEGS",
    "LOWER_BODY",
    "NUM_JOINTS",
    "PARENTS",
    "PELVIS",
    "REST_JOINTS",
    "UPPER_BODY",
    "Skeleton",
    "joint_index",
    "load_rest_joints",
]
