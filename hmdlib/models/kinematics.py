"""Moved: the decoder's kinematics is the skeleton layer's one forward kinematics,
:class:`hmdlib.skeleton.kinematics.LevelKinematics`. This name is kept so that old imports keep working."""

from hmdlib.skeleton.kinematics import LevelKinematics

__all__ = ["LevelKinematics"]
