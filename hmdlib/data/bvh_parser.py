"""A small, fast BVH (Biovision Hierarchy) reader and its forward kinematics, in the file's own skeleton.

The bottom of BVH import: :mod:`hmdlib.data.retarget` builds on it (a BVH rig onto SMPL-22), and
:func:`hmdlib.data.bvh.load_bvh` puts the two together. Nothing here knows about SMPL.

Why our own parser: the BVH libraries on PyPI either reject the per-joint position channels of the
Bandai Namco files or build one Python object per joint and frame (seconds per clip). Here the hierarchy
is read token by token and the MOTION block in one ``numpy`` call; Euler angles are converted in one
batched call of :func:`hmdlib.geometry.so3.euler_to_matrix`.

BVH semantics used:

* ``CHANNELS`` rotation order ``Zrotation Xrotation Yrotation`` means the intrinsic rotation
  ``R = R_Z(a) R_X(b) R_Y(c)`` (roma's upper-case convention ``"ZXY"``), angles in degrees.
* A joint's translation relative to its parent is its ``OFFSET``; where the joint has position channels,
  their values *replace* the offset on those axes (the Bandai files hold the offset in the non-root
  position channels, and the root's OFFSET is a rest placement that the channels supersede).
* Global pose of joint j: ``T_j = T_parent(j) [[R_j_local, t_j], [0, 1]]``, positions in file units.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3

__all__ = [
    "BvhSkeleton",
    "BvhData",
    "parse_bvh",
    "bvh_forward_kinematics",
    "bvh_pose_forward_kinematics",
]

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class BvhSkeleton:
    """The HIERARCHY block: joints in file order (parents before children).

    offsets: shape=[J, 3] file units; channels[j]: channel names of joint j in file order;
    end_sites[j]: OFFSET of joint j's End Site, or None.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: tuple[np.ndarray | None, ...]

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass(frozen=True)
class BvhData:
    """A parsed BVH file: skeleton, per-frame channel values shape=[T, C] (float64) and frame time (s)."""

    path: str
    skeleton: BvhSkeleton
    motion: np.ndarray
    frame_time: float

    @property
    def fps(self) -> float:
        """``1 / frame_time``, rounded to an integer when within 0.02 % of one (files store 0.0333333)."""
        fps = 1.0 / self.frame_time
        return float(round(fps)) if abs(fps - round(fps)) < 2e-4 * fps else fps

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])


def _fail(path, message: str) -> MotionDataError:
    return MotionDataError(f"{path}: {message}")


def _float(token: str, path, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise _fail(path, f"non-numeric token {token!r} in {what}") from None
    if not np.isfinite(value):
        raise _fail(path, f"non-finite value {token!r} in {what}")
    return value


def _parse_hierarchy(tokens: list[str], path) -> tuple[BvhSkeleton, int]:
    """Parse tokens from 'HIERARCHY' up to 'MOTION'; returns the skeleton and the index after 'MOTION'."""
    if not tokens or tokens[0].upper() != "HIERARCHY":
        raise _fail(path, "not a BVH file (it does not start with HIERARCHY)")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: list[np.ndarray | None] = []
    stack: list[int] = []  # joint index per open brace; -2 marks an End Site block
    pending: int | None = None  # joint (or -2) whose '{' comes next
    i, n = 1, len(tokens)
    while i < n:
        tok = tokens[i]
        key = tok.upper()
        if key in ("ROOT", "JOINT"):
            if i + 1 >= n:
                raise _fail(path, f"truncated hierarchy after {tok}")
            if key == "JOINT" and not stack:
                raise _fail(path, "JOINT outside of any ROOT block")
            if stack and stack[-1] == -2:
                raise _fail(path, "JOINT inside an End Site block")
            parent = stack[-1] if stack else -1
            if key == "ROOT" and names:
                raise _fail(path, "more than one ROOT (only one skeleton per file is supported)")
            names.append(tokens[i + 1])
            parents.append(parent)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            end_sites.append(None)
            pending = len(names) - 1
            i += 2
        elif key == "END":
            if not stack or stack[-1] == -2:
                raise _fail(path, "End Site outside of a joint")
            pending = -2
            i += 2  # 'End Site'
        elif tok == "{":
            if pending is None:
                raise _fail(path, "unexpected '{' in the hierarchy")
            stack.append(pending)
            pending = None
            i += 1
        elif tok == "}":
            if not stack:
                raise _fail(path, "unbalanced '}' in the hierarchy")
            stack.pop()
            i += 1
        elif key == "OFFSET":
            if not stack or i + 3 >= n:
                raise _fail(path, "OFFSET outside a joint or truncated")
            values = [_float(t, path, "OFFSET") for t in tokens[i + 1 : i + 4]]
            owner = stack[-1]
            if owner == -2:
                end_sites[stack[-2]] = np.array(values)
            else:
                offsets[owner] = values
            i += 4
        elif key == "CHANNELS":
            if not stack or stack[-1] == -2 or i + 1 >= n:
                raise _fail(path, "CHANNELS outside a joint or truncated")
            try:
                count = int(tokens[i + 1])
            except ValueError:
                raise _fail(
                    path, f"non-numeric channel count {tokens[i + 1]!r} for joint {names[stack[-1]]}"
                ) from None
            chans = tuple(tokens[i + 2 : i + 2 + count])
            bad = [c for c in chans if c.lower() not in _CHANNEL_NAMES]
            if len(chans) != count or bad:
                raise _fail(
                    path,
                    f"joint {names[stack[-1]]}: CHANNELS {count} lists {len(chans)} names, unknown {bad}",
                )
            rot = "".join(c[0].upper() for c in chans if c.lower().endswith("rotation"))
            if rot and (len(rot) != 3 or len(set(rot)) != 3):
                raise _fail(
                    path, f"joint {names[stack[-1]]}: rotation channels {rot!r} are not 3 distinct axes"
                )
            channels[stack[-1]] = chans
            i += 2 + count
        elif key == "MOTION":
            if stack:
                raise _fail(path, "hierarchy has unclosed '{' before MOTION")
            if not names:
                raise _fail(path, "hierarchy has no joints")
            skeleton = BvhSkeleton(
                names=tuple(names),
                parents=tuple(parents),
                offsets=np.asarray(offsets, dtype=np.float64),
                channels=tuple(channels),
                end_sites=tuple(end_sites),
            )
            return skeleton, i + 1
        else:
            raise _fail(path, f"unexpected token {tok!r} in the hierarchy")
    raise _fail(path, "truncated file: no MOTION section")


_CHANNEL_NAMES = {f"{a}{k}" for a in "xyz" for k in ("position", "rotation")}
_FRAMES = re.compile(rb"Frames:\s*(\S+)\s*Frame\s+Time:\s*(\S+)\s*", re.IGNORECASE)


def parse_bvh(path: str | Path) -> BvhData:
    """Read a BVH file. Raises :class:`MotionDataError` naming the file and the problem.

    Checks: a well-formed hierarchy, a positive finite frame time, numeric channel values, exactly
    ``Frames x sum(CHANNELS)`` values, no NaN/inf.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from exc
    head, sep, body = raw.partition(b"MOTION")
    if not sep:
        raise _fail(path, "truncated or not a BVH file: no MOTION section")
    try:
        tokens = head.decode("utf-8", errors="replace").split() + ["MOTION"]
    except Exception as exc:  # pragma: no cover - decode with errors="replace" does not raise
        raise _fail(path, f"cannot decode the hierarchy ({exc})") from exc
    skeleton, _ = _parse_hierarchy(tokens, path)
    m = _FRAMES.match(body.lstrip())
    if m is None:
        raise _fail(path, "MOTION section lacks 'Frames:' and 'Frame Time:' lines")
    try:
        num_frames = int(m.group(1))
    except ValueError:
        raise _fail(path, f"non-numeric frame count {m.group(1).decode(errors='replace')!r}") from None
    frame_time = _float(m.group(2).decode(errors="replace"), path, "Frame Time")
    if frame_time <= 0:
        raise _fail(path, f"frame time must be positive, got {frame_time}")
    if num_frames <= 0:
        raise _fail(path, f"no frames (Frames: {num_frames})")
    data = body.lstrip()[m.end() :]
    C = skeleton.num_channels
    lines = data.split(b"\n")
    rows = [ln for ln in lines if ln.strip()]
    if len(rows) < num_frames:
        raise _fail(path, f"truncated: header says {num_frames} frames, file has {len(rows)}")
    try:
        values = np.array(b" ".join(rows[:num_frames]).split(), dtype=np.float64)
    except ValueError:
        bad = next((t for t in b" ".join(rows[:num_frames]).split() if not _is_number(t)), b"?")
        raise _fail(path, f"non-numeric token {bad.decode(errors='replace')!r} in the MOTION data") from None
    if values.size != num_frames * C:
        counts = [len(r.split()) for r in rows[:num_frames]]
        wrong = next((k for k, c in enumerate(counts) if c != C), None)
        where = f" (frame {wrong} has {counts[wrong]})" if wrong is not None else ""
        raise _fail(path, f"inconsistent channel count: hierarchy declares {C} channels per frame{where}")
    if not np.isfinite(values).all():
        frame = int(np.argmax(~np.isfinite(values.reshape(num_frames, C)).all(1)))
        raise _fail(path, f"NaN or inf in the MOTION data (first at frame {frame})")
    return BvhData(
        path=str(path), skeleton=skeleton, motion=values.reshape(num_frames, C), frame_time=frame_time
    )


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def bvh_forward_kinematics(data: BvhData, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Global joint rotations and positions of a parsed BVH, vectorised over frames.

    scale: metres per file unit (applied to offsets and position channels).
    -> (rotations shape=[T, J, 3, 3], positions shape=[T, J, 3]), float64, in the file's world frame.
    """
    sk = data.skeleton
    T, J = data.num_frames, len(sk.names)
    local_t = np.broadcast_to(sk.offsets * scale, (T, J, 3)).copy()
    local_R = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
    col = 0
    # group joints by rotation order so Euler conversion is one batched call per order
    by_order: dict[str, tuple[list[int], list[list[int]]]] = {}
    for j, chans in enumerate(sk.channels):
        rot_cols, order = [], ""
        for k, c in enumerate(chans):
            axis, kind = _AXES[c[0].lower()], c[1:].lower()
            if kind == "position":
                local_t[:, j, axis] = data.motion[:, col + k] * scale
            else:
                rot_cols.append(col + k)
                order += c[0].upper()
        col += len(chans)
        if order:
            if len(order) != 3 or len(set(order)) != 3:
                raise _fail(
                    data.path, f"joint {sk.names[j]}: rotation channels {order!r} are not 3 distinct axes"
                )
            by_order.setdefault(order, ([], []))
            by_order[order][0].append(j)
            by_order[order][1].append(rot_cols)
    for order, (joints, cols) in by_order.items():
        angles = torch.from_numpy(data.motion[:, np.asarray(cols)])  # [T, n, 3]
        local_R[:, joints] = so3.euler_to_matrix(order, angles, degrees=True).numpy()
    glob_R = np.empty_like(local_R)
    glob_t = np.empty_like(local_t)
    for j, p in enumerate(sk.parents):
        if p < 0:
            glob_R[:, j], glob_t[:, j] = local_R[:, j], local_t[:, j]
        else:
            glob_R[:, j] = glob_R[:, p] @ local_R[:, j]
            glob_t[:, j] = glob_t[:, p] + np.einsum("tab,tb->ta", glob_R[:, p], local_t[:, j])
    return glob_R, glob_t


def bvh_pose_forward_kinematics(
    skeleton: BvhSkeleton, local_rotations: dict[str, np.ndarray] | None = None, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations [J, 3, 3] and positions [J, 3] of one pose given by offsets and local rotations.

    local_rotations: joint name -> [3, 3] (joints not listed: identity, i.e. the BVH rest pose).
    """
    local_rotations = local_rotations or {}
    J = len(skeleton.names)
    R, p = np.zeros((J, 3, 3)), np.zeros((J, 3))
    for j, (name, parent) in enumerate(zip(skeleton.names, skeleton.parents, strict=True)):
        L = np.asarray(local_rotations.get(name, np.eye(3)), dtype=np.float64)
        t = skeleton.offsets[j] * scale
        R[j], p[j] = (L, t) if parent < 0 else (R[parent] @ L, p[parent] + R[parent] @ t)
    return R, p
