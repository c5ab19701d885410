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

What the reader checks (:func:`parse_bvh`; every error is a :class:`~hmdlib.errors.MotionDataError` that
starts with the file's path and names the line): the structure of the hierarchy (``{`` after every
``ROOT``/``JOINT``/``End Site``, balanced braces, exactly one ``OFFSET`` per joint and End Site, exactly one
``CHANNELS`` per joint, no repeated channel, unique joint names), a ``Frames:`` count equal to the number of
motion lines, exactly ``sum(CHANNELS)`` values on every motion line, numbers only, no NaN/inf, nothing beyond
:data:`MAX_ANGLE_DEGREES` / :data:`MAX_POSITION`, and a line break after the last line (a file cut inside its
last number would otherwise read a wrong value). Harmless variants are read to the same motion: CRLF or CR
line endings, tabs, blank lines, a UTF-8 byte-order mark, UTF-16 with a byte-order mark, Latin-1 names.
"""

from __future__ import annotations

import codecs
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3

FINGERPRINT_MODULES = ("hmdlib.geometry.so3",)
"""Modules outside hmdlib.data whose code decides this one's numbers: part of the real-data cache key
(:func:`hmdlib.data.cache.code_fingerprint`), so that editing them rebuilds imported data."""

__all__ = [
    "BvhSkeleton",
    "BvhData",
    "MAX_ANGLE_DEGREES",
    "MAX_POSITION",
    "parse_bvh",
    "bvh_forward_kinematics",
    "bvh_pose_forward_kinematics",
]

_AXES = {"x": 0, "y": 1, "z": 2}

MAX_ANGLE_DEGREES = 1e5
"""The largest rotation channel value read (degrees, about 280 turns; the Bandai and CMU files stay within
180): beyond it a value is corrupt, and its sine would be rounding noise."""
MAX_POSITION = 1e6
"""The largest position channel or OFFSET component read, in file units (10 km in centimetres)."""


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


def _fail(path, message: str, line: int | None = None) -> MotionDataError:
    where = f"line {line}: " if line is not None else ""
    return MotionDataError(f"{path}: {where}{message}")


def _float(token: str, path, what: str, line: int | None = None, bound: float = MAX_POSITION) -> float:
    try:
        value = float(token)
    except ValueError:
        raise _fail(path, f"non-numeric token {token!r} in {what}", line) from None
    if not np.isfinite(value):
        raise _fail(path, f"non-finite value {token!r} in {what}", line)
    if abs(value) > bound:
        raise _fail(path, f"{what} value {token} is beyond {bound:g} (a corrupt value)", line)
    return value


def _decode_token(token: bytes) -> str:
    try:
        return token.decode("utf-8")
    except UnicodeDecodeError:
        return token.decode("latin-1")  # names from older Windows tools


_KEYWORDS = {"HIERARCHY", "ROOT", "JOINT", "END", "SITE", "OFFSET", "CHANNELS", "MOTION", "{", "}"}


class _Joint:
    """A ROOT, JOINT or End Site block while it is being read."""

    __slots__ = ("index", "line", "offset", "channels")

    def __init__(self, index: int, line: int):
        self.index, self.line = index, line  # index -1: an End Site
        self.offset: list[float] | None = None
        self.channels: tuple[str, ...] | None = None


def _parse_hierarchy(tokens: list[tuple[str, int]], path) -> BvhSkeleton:
    """Parse the tokens (text, line number) between 'HIERARCHY' and 'MOTION' (both excluded)."""
    names: list[str] = []
    first_line: dict[str, int] = {}
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: list[np.ndarray | None] = []
    stack: list[_Joint] = []  # the open blocks
    closed_root = False
    i, n = 0, len(tokens)

    def expect_brace(k: int, what: str, line: int) -> None:
        if k >= n or tokens[k][0] != "{":
            got = f"{tokens[k][0]!r} on line {tokens[k][1]}" if k < n else "the end of the hierarchy"
            raise _fail(path, f"{what} must be followed by '{{', got {got}", line)

    while i < n:
        tok, line = tokens[i]
        key = tok.upper()
        if key in ("ROOT", "JOINT"):
            if key == "ROOT" and (names or closed_root):
                raise _fail(path, "more than one ROOT (only one skeleton per file is supported)", line)
            if key == "JOINT" and not stack:
                raise _fail(path, "JOINT outside of any ROOT block", line)
            if stack and stack[-1].index < 0:
                raise _fail(path, "JOINT inside an End Site block", line)
            if i + 1 >= n or tokens[i + 1][0].upper() in _KEYWORDS:
                got = repr(tokens[i + 1][0]) if i + 1 < n else "nothing"
                raise _fail(path, f"{tok} without a name (followed by {got})", line)
            name = tokens[i + 1][0]
            if name in first_line:
                raise _fail(
                    path,
                    f"joint name {name!r} repeats (first on line {first_line[name]}); joint names must be unique",
                    line,
                )
            expect_brace(i + 2, f"{tok} {name}", line)
            first_line[name] = line
            parents.append(stack[-1].index if stack else -1)
            names.append(name)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            end_sites.append(None)
            stack.append(_Joint(len(names) - 1, line))
            i += 3
        elif key == "END":
            if not stack or stack[-1].index < 0:
                raise _fail(path, "End Site outside of a joint", line)
            if i + 1 >= n or tokens[i + 1][0].upper() != "SITE":
                raise _fail(
                    path, f"'End' must be followed by 'Site' (in joint {names[stack[-1].index]})", line
                )
            expect_brace(i + 2, "End Site", line)
            stack.append(_Joint(-1, line))
            i += 3
        elif tok == "}":
            if not stack:
                raise _fail(path, "unbalanced '}' in the hierarchy", line)
            block = stack.pop()
            what = f"joint {names[block.index]}" if block.index >= 0 else "End Site"
            if block.offset is None:
                raise _fail(path, f"{what} (line {block.line}) has no OFFSET", line)
            if block.index >= 0 and block.channels is None:
                raise _fail(path, f"{what} (line {block.line}) has no CHANNELS", line)
            if block.index < 0:
                end_sites[stack[-1].index] = np.array(block.offset)
            else:
                offsets[block.index] = block.offset
                channels[block.index] = block.channels
            closed_root = closed_root or not stack
            i += 1
        elif key == "OFFSET":
            if not stack:
                raise _fail(path, "OFFSET outside a joint", line)
            block = stack[-1]
            what = f"joint {names[block.index]}" if block.index >= 0 else "End Site"
            if block.offset is not None:
                raise _fail(path, f"{what}: a second OFFSET", line)
            if i + 3 >= n:
                raise _fail(path, f"{what}: truncated OFFSET", line)
            block.offset = [_float(t, path, f"OFFSET of {what}", ln) for t, ln in tokens[i + 1 : i + 4]]
            i += 4
        elif key == "CHANNELS":
            if not stack or stack[-1].index < 0 or i + 1 >= n:
                raise _fail(path, "CHANNELS outside a joint or truncated", line)
            block = stack[-1]
            joint = names[block.index]
            if block.channels is not None:
                raise _fail(path, f"joint {joint}: a second CHANNELS", line)
            try:
                count = int(tokens[i + 1][0])
            except ValueError:
                raise _fail(
                    path, f"non-numeric channel count {tokens[i + 1][0]!r} for joint {joint}", line
                ) from None
            if not 0 <= count <= 6:
                raise _fail(path, f"joint {joint}: CHANNELS {count}, expected 0 to 6", line)
            chans = tuple(t for t, _ in tokens[i + 2 : i + 2 + count])
            bad = [c for c in chans if c.lower() not in _CHANNEL_NAMES]
            if len(chans) != count or bad:
                raise _fail(
                    path, f"joint {joint}: CHANNELS {count} lists {len(chans)} names, unknown {bad}", line
                )
            if len({c.lower() for c in chans}) != count:
                raise _fail(path, f"joint {joint}: CHANNELS {' '.join(chans)} repeats a channel", line)
            rot = "".join(c[0].upper() for c in chans if c.lower().endswith("rotation"))
            if rot and len(rot) != 3:
                raise _fail(path, f"joint {joint}: rotation channels {rot!r} are not 3 distinct axes", line)
            block.channels = chans
            i += 2 + count
        else:
            raise _fail(path, f"unexpected token {tok!r} in the hierarchy", line)
    if stack:
        raise _fail(
            path, f"hierarchy has unclosed '{{' before MOTION (block opened on line {stack[-1].line})"
        )
    if not names:
        raise _fail(path, "hierarchy has no joints")
    return BvhSkeleton(
        names=tuple(names),
        parents=tuple(parents),
        offsets=np.asarray(offsets, dtype=np.float64),
        channels=tuple(channels),
        end_sites=tuple(end_sites),
    )


_CHANNEL_NAMES = {f"{a}{k}" for a in "xyz" for k in ("position", "rotation")}
_FRAMES = re.compile(rb"\s*Frames\s*:\s*(\S*)\s*", re.IGNORECASE)
_FRAME_TIME = re.compile(rb"\s*Frame\s+Time\s*:\s*(\S*)\s*", re.IGNORECASE)


def _text_bytes(raw: bytes, path) -> bytes:
    """The file's bytes as ASCII-compatible text: a UTF-8 byte-order mark dropped, UTF-16 re-encoded."""
    if raw.startswith(codecs.BOM_UTF8):
        return raw[len(codecs.BOM_UTF8) :]
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        try:
            return raw.decode("utf-16").encode("utf-8")
        except UnicodeDecodeError as exc:
            raise _fail(path, f"damaged UTF-16 text ({exc.reason} at byte {exc.start})") from None
    return raw


def parse_bvh(path: str | Path) -> BvhData:
    """Read a BVH file. Raises :class:`MotionDataError` naming the file, the line and the problem.

    Checks (module docstring): a well-formed hierarchy with unique joint names, a positive finite frame
    time, a ``Frames:`` count equal to the number of motion lines, ``sum(CHANNELS)`` numbers on every line,
    no NaN/inf or corrupt magnitudes, a line break after the last line.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from exc
    lines = _text_bytes(raw, path).splitlines()  # \n, \r\n and \r alike
    tokens: list[tuple[str, int]] = []  # the hierarchy's, after HIERARCHY and before MOTION
    started, motion_at = False, None  # motion_at: index of the MOTION line
    for k, text in enumerate(lines):
        words = text.split()
        if not words:
            continue
        if not started:
            if words[0].upper() != b"HIERARCHY":
                raise _fail(path, "not a BVH file (it does not start with HIERARCHY)", k + 1)
            started, words = True, words[1:]
        for w, word in enumerate(words):
            if word.upper() == b"MOTION":
                if w + 1 < len(words):
                    raise _fail(path, f"unexpected {_decode_token(words[w + 1])!r} after MOTION", k + 1)
                motion_at = k
                break
            tokens.append((_decode_token(word), k + 1))
        if motion_at is not None:
            break
    if not started:
        raise _fail(path, "not a BVH file (it does not start with HIERARCHY)")
    if motion_at is None:
        raise _fail(path, "truncated or not a BVH file: no MOTION section")
    skeleton = _parse_hierarchy(tokens, path)

    rest = [
        (k + 1, text) for k, text in enumerate(lines[motion_at + 1 :], start=motion_at + 1) if text.strip()
    ]
    if len(rest) < 2 or not _FRAMES.fullmatch(rest[0][1]) or not _FRAME_TIME.fullmatch(rest[1][1]):
        raise _fail(path, "MOTION section lacks 'Frames:' and 'Frame Time:' lines", motion_at + 1)
    (frames_line, frames_text), (time_line, time_text) = rest[0], rest[1]
    count_token = _FRAMES.fullmatch(frames_text).group(1).decode("latin-1")
    try:
        num_frames = int(count_token)
    except ValueError:
        raise _fail(path, f"non-numeric frame count {count_token!r}", frames_line) from None
    time_token = _FRAME_TIME.fullmatch(time_text).group(1).decode("latin-1")
    frame_time = _float(time_token, path, "Frame Time", time_line)
    if frame_time <= 0:
        raise _fail(path, f"frame time must be positive, got {frame_time}", time_line)
    if num_frames <= 0:
        raise _fail(path, f"no frames (Frames: {num_frames})", frames_line)
    rows = rest[2:]
    if len(rows) != num_frames:
        what = "truncated: header" if len(rows) < num_frames else "header"
        raise _fail(
            path,
            f"{what} says {num_frames} frames (line {frames_line}), the MOTION section has {len(rows)} lines "
            "of values",
        )
    C = skeleton.num_channels
    parts = [text.split() for _, text in rows]
    for (line, _), values in zip(rows, parts, strict=True):
        if len(values) != C:
            raise _fail(
                path,
                f"inconsistent channel count: {len(values)} values, the hierarchy declares {C} channels",
                line,
            )
    try:
        values = np.array(b" ".join(text for _, text in rows).split(), dtype=np.float64).reshape(
            num_frames, C
        )
    except ValueError:
        line, token = next(
            ((ln, t) for (ln, _), p in zip(rows, parts, strict=True) for t in p if not _is_number(t)),
            (None, b"?"),
        )
        raise _fail(path, f"non-numeric token {token.decode('latin-1')!r} in the MOTION data", line) from None
    _check_values(values, skeleton, rows, parts, path)
    if not raw.rstrip(b" \t\x00").endswith((b"\n", b"\r")):
        raise _fail(
            path,
            f"truncated: the file ends inside its last line (frame {num_frames - 1}) without a line break, so "
            "its last value may be cut short; if the file is complete, end it with a line break",
            rows[-1][0],
        )
    return BvhData(path=str(path), skeleton=skeleton, motion=values, frame_time=frame_time)


def _check_values(values: np.ndarray, skeleton: BvhSkeleton, rows, parts, path) -> None:
    """No NaN/inf, no rotation beyond MAX_ANGLE_DEGREES, no position beyond MAX_POSITION."""
    columns = [
        (name, c) for name, chans in zip(skeleton.names, skeleton.channels, strict=True) for c in chans
    ]
    bound = np.array(
        [MAX_ANGLE_DEGREES if c.lower().endswith("rotation") else MAX_POSITION for _, c in columns]
    )
    bad = ~(np.abs(values) <= bound)  # NaN compares False
    if not bad.any():
        return
    frame, col = map(int, np.argwhere(bad)[0])
    name, channel = columns[col]
    token = parts[frame][col].decode("latin-1")
    where = f"frame {frame}, joint {name} {channel}"
    if not np.isfinite(values[frame, col]):
        raise _fail(path, f"NaN or inf in the MOTION data ({token!r} at {where})", rows[frame][0])
    unit = "degrees" if channel.lower().endswith("rotation") else "file units"
    raise _fail(
        path,
        f"{token} {unit} at {where} is beyond {bound[col]:g} "
        f"({'MAX_ANGLE_DEGREES' if unit == 'degrees' else 'MAX_POSITION'}; a corrupt value)",
        rows[frame][0],
    )


def _is_number(token: bytes) -> bool:
    try:
        np.array([token], dtype=np.float64)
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
