"""BVH import: :func:`load_bvh` reads a clip (:mod:`hmdlib.data.bvh_parser`) and retargets it onto the
SMPL-22 skeleton (:mod:`hmdlib.data.retarget`).

The layers, bottom up: ``bvh_parser`` (the file format and its forward kinematics, in the rig's own
skeleton) <- ``retarget`` (a rig onto SMPL-22) <- this module. The parser's names are re-exported here, so
``from hmdlib.data.bvh import parse_bvh, bvh_forward_kinematics`` keeps working.
"""

from __future__ import annotations

from pathlib import Path

from hmdlib.data import bvh_parser
from hmdlib.data.bvh_parser import (  # noqa: F401 (re-exported: the parser's __all__ is part of ours)
    BvhData,
    BvhSkeleton,
    bvh_forward_kinematics,
    bvh_pose_forward_kinematics,
    parse_bvh,
)
from hmdlib.data.motion import MotionSequence
from hmdlib.data.retarget import retarget_bvh

__all__ = [*bvh_parser.__all__, "load_bvh"]


def load_bvh(
    path: str | Path, skeleton_map: str = "auto", skeleton=None, torso: str = "natural"
) -> MotionSequence:
    """Import a BVH clip as a :class:`~hmdlib.data.motion.MotionSequence` on the SMPL-22 skeleton.

    skeleton_map: ``"auto"`` (pick the joint map whose names fit), ``"bandai"``, ``"cmu"`` (either CMU
    naming) or ``"cmu_3dsmax"``; see :data:`hmdlib.data.retarget.SKELETON_FAMILIES`.
    torso: ``"natural"`` (SMPL's own spine, neck and collar shape; default) or ``"follow"`` (every chain
    bone along the rig's), see :func:`hmdlib.data.retarget.aligned_joints`.
    The motion is retargeted by :func:`hmdlib.data.retarget.retarget_bvh`; the root position is the
    world pelvis position in metres with the source's heights kept (both Bandai and CMU have their floor
    near y = 0), at the source frame rate.
    """
    return retarget_bvh(parse_bvh(path), skeleton_map=skeleton_map, skeleton=skeleton, torso=torso)
