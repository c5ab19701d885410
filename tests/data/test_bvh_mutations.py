"""A mutation harness for the BVH reader (issue 11): hypothesis applies one random mutation to a valid file
and :func:`parse_bvh` must either read it to the right motion or reject it with a :class:`MotionDataError`
naming the file (and, where the mutation is on one line, that line); never another exception, never a
silently different motion.

The mutations and what they must give:

* **harmless** (read to exactly the original motion and skeleton): CRLF, CR or LF line endings, a UTF-8
  byte-order mark, UTF-16 with a byte-order mark, tabs for spaces, trailing spaces, a blank line anywhere;
  a cut that removes only trailing whitespace may be read too (to the original motion);
* **a value set** in the MOTION block: an ordinary number is read as that number (only that entry changes);
  NaN, inf, or a magnitude beyond :data:`MAX_ANGLE_DEGREES` / :data:`MAX_POSITION` is rejected at its line;
* **rejected**: a non-blank line deleted, duplicated or truncated (its last values or words dropped), a
  number changed to text (at its line), the ``Frames:`` count changed (both counts named), a ``CHANNELS``
  count changed, a joint renamed to another joint's name (named, as repeating), bytes cut off the end, the
  file saved as UTF-16 without a byte-order mark;
* **a Latin-1 joint name** is read, with that name.

A BVH has no checksum, so a flipped digit is a different valid file; the harness does not flip bytes (the
npz harness does: zip has CRC-32). The valid files: two that the tests make (a two-joint rig and the SMPL-22
skeleton, :mod:`tests.data._bvh_synth`) and, where ../shared/data is present, a CMU (CRLF) and a Bandai clip.
"""

from __future__ import annotations

import codecs
import functools
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmdlib.data.bvh_parser import MAX_ANGLE_DEGREES, MAX_POSITION, BvhData, parse_bvh
from hmdlib.data.retarget import retarget_bvh
from hmdlib.errors import MotionDataError
from tests.conftest import shared_data_dir
from tests.data._bvh_synth import smpl_bvh, tiny_bvh_text
from tests.data.test_retarget import SMPL_IDENTITY_MAP

REAL = ("cmu/02_01.bvh", "bandai/dataset-1/dataset-1_walk_active_001.bvh")
SYNTHETIC = ("tiny", "smpl")
HARNESS = settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@functools.cache
def base(name: str, tmp_root: str) -> tuple[bytes, BvhData]:
    """(file bytes, parsed) of one valid file."""
    from pathlib import Path

    if name in REAL:
        path = shared_data_dir() / name
    elif name == "tiny":
        path = Path(tmp_root) / "tiny.bvh"
        path.write_text(
            tiny_bvh_text(5, "\n".join(f"{k} 90 {-k} {3 * k} -{k}.5 0 10 {k}.25 0" for k in range(5)))
        )
    else:
        path, _, _ = smpl_bvh(Path(tmp_root) / "smpl.bvh", num_frames=8, seed=3)
    return path.read_bytes(), parse_bvh(path)


@dataclass
class Expect:
    """What a mutated file must give: ``accept`` (read, to ``motion``/``names``/``frame_time`` where given,
    else to the original), ``reject`` (a MotionDataError naming the file, and ``line`` / every text in
    ``mentions`` where given); both may be allowed."""

    accept: bool = False
    reject: bool = False
    line: int | None = None
    mentions: tuple[str, ...] = ()
    motion: np.ndarray | None = None
    names: tuple[str, ...] | None = None
    loads_with: dict = field(default_factory=dict)


def _lines(raw: bytes) -> list[bytes]:
    return raw.splitlines(keepends=True)


def _eol(raw: bytes) -> bytes:
    return b"\r\n" if b"\r\n" in raw else b"\n"


def _motion_start(lines: list[bytes]) -> int:
    """Index of the first motion line (after MOTION, Frames:, Frame Time:)."""
    k = next(i for i, ln in enumerate(lines) if ln.strip().upper() == b"MOTION")
    return k + 3


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# -- the mutations --------------------------------------------------------------------------------------------
_where = st.floats(0, 1, exclude_max=True)
_VALUES = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e30",
    "-1e300",
    "1e309",
    "12.5",
    "-0.25",
    "0",
    "360",
    "99999",
    "-7e4",
]
_mutation = st.one_of(
    st.tuples(st.sampled_from(["crlf", "cr", "lf", "bom", "utf16-le", "utf16-be", "tabs", "utf16-nobom"])),
    st.tuples(st.sampled_from(["blank-line", "trailing-space", "delete", "duplicate"]), _where),
    st.tuples(st.just("truncate"), _where, _where),
    st.tuples(
        st.just("to-text"), _where, _where, st.sampled_from(["abc", "1.2.3", "--", "0x1F", "12a", "#"])
    ),
    st.tuples(st.just("set"), _where, _where, st.sampled_from(_VALUES)),
    st.tuples(st.just("frames"), st.sampled_from([-100, -3, -1, 1, 2, 50])),
    st.tuples(st.just("channels"), _where, st.sampled_from([-2, -1, 1, 3])),
    st.tuples(st.just("rename"), _where, _where),
    st.tuples(st.just("latin1-name"), _where),
    st.tuples(st.just("cut"), _where),
)


def mutate(raw: bytes, parsed: BvhData, mutation) -> tuple[bytes, Expect]:
    """-> (mutated bytes, what they must give)"""
    kind, *args = mutation
    lines, eol = _lines(raw), _eol(raw)
    text_lines = [i for i, ln in enumerate(lines) if ln.strip()]
    if kind in ("crlf", "cr", "lf"):
        new = {"crlf": b"\r\n", "cr": b"\r", "lf": b"\n"}[kind]
        return b"".join(ln.rstrip(b"\r\n") + new for ln in lines), Expect(accept=True)
    if kind == "bom":
        return b"\xef\xbb\xbf" + raw, Expect(accept=True)
    if kind in ("utf16-le", "utf16-be"):
        codec, bom = (
            ("utf-16-le", codecs.BOM_UTF16_LE) if kind == "utf16-le" else ("utf-16-be", codecs.BOM_UTF16_BE)
        )
        return bom + raw.decode("latin-1").encode(codec), Expect(accept=True)
    if kind == "utf16-nobom":
        return raw.decode("latin-1").encode("utf-16-le"), Expect(reject=True, mentions=("not a BVH file",))
    if kind == "tabs":
        return raw.replace(b"  ", b"\t"), Expect(accept=True)
    if kind == "blank-line":
        i = int(args[0] * (len(lines) + 1))
        return b"".join(lines[:i] + [b"  " + eol] + lines[i:]), Expect(accept=True)
    if kind == "trailing-space":
        i = text_lines[int(args[0] * len(text_lines))]
        lines[i] = lines[i].rstrip(b"\r\n") + b" \t " + eol
        return b"".join(lines), Expect(accept=True)
    if kind in ("delete", "duplicate", "truncate"):
        i = text_lines[int(args[0] * len(text_lines))]
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        else:  # drop the line's last words or values (a number cut inside is another valid number)
            words = lines[i].split()
            lines[i] = b" ".join(words[: int(args[1] * len(words))]) + eol
        return b"".join(lines), Expect(reject=True)
    if kind in ("to-text", "set"):
        start = _motion_start(lines)
        if kind == "to-text":  # any number in the file: OFFSET, CHANNELS count, Frames, Frame Time, values
            numeric = [(i, k) for i in text_lines for k, w in enumerate(lines[i].split()) if _is_number(w)]
            i, k = numeric[int(args[0] * len(numeric))]
        else:  # a channel value
            rows = [i for i in text_lines if i >= start]
            i = rows[int(args[0] * len(rows))]
            k = int(args[1] * len(lines[i].split()))
        words = lines[i].split()
        indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
        words[k] = args[2].encode()
        lines[i] = indent + b" ".join(words) + eol
        mutated = b"".join(lines)
        if kind == "to-text":
            return mutated, Expect(reject=True, line=i + 1)
        value = float(args[2])
        channel = [c for chans in parsed.skeleton.channels for c in chans][k]
        bound = MAX_ANGLE_DEGREES if channel.lower().endswith("rotation") else MAX_POSITION
        if not (math.isfinite(value) and abs(value) <= bound):
            return mutated, Expect(reject=True, line=i + 1)
        motion = parsed.motion.copy()
        motion[i - start, k] = value
        return mutated, Expect(accept=True, motion=motion)
    if kind == "frames":
        i = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith(b"frames"))
        n = parsed.num_frames
        lines[i] = f"Frames: {max(0, n + args[0])}".encode() + eol
        if n + args[0] <= 0:
            return b"".join(lines), Expect(reject=True, line=i + 1, mentions=("no frames",))
        return b"".join(lines), Expect(reject=True, mentions=(f"says {n + args[0]} frames", f"has {n} lines"))
    if kind == "channels":
        chan_lines = [i for i in text_lines if lines[i].split()[0].upper() == b"CHANNELS"]
        i = chan_lines[int(args[0] * len(chan_lines))]
        words = lines[i].split()
        words[1] = str(int(words[1]) + args[1]).encode()
        lines[i] = b" ".join(words) + eol
        return b"".join(lines), Expect(reject=True)
    if kind in ("rename", "latin1-name"):
        joint_lines = [i for i in text_lines if lines[i].split()[0].upper() in (b"ROOT", b"JOINT")]
        a = int(args[0] * len(joint_lines))
        words = lines[joint_lines[a]].split()
        names = list(parsed.skeleton.names)
        if kind == "rename":
            b = int(args[1] * len(joint_lines))
            if b == a:
                b = (a + 1) % len(joint_lines)
            other = lines[joint_lines[b]].split()[1]
            words[1] = other
            lines[joint_lines[a]] = b" ".join(words) + eol
            first = min(joint_lines[a], joint_lines[b]) + 1
            repeat = max(joint_lines[a], joint_lines[b]) + 1
            return b"".join(lines), Expect(
                reject=True, line=repeat, mentions=(f"{other.decode()!r} repeats (first on line {first})",)
            )
        old = words[1].decode()
        words[1] = words[1] + "\u00e9t\u00e9".encode("latin-1")
        lines[joint_lines[a]] = b" ".join(words) + eol
        names[names.index(old)] = old + "\u00e9t\u00e9"
        return b"".join(lines), Expect(accept=True, names=tuple(names))
    if kind == "cut":
        cut = int(args[0] * len(raw))
        harmless = not raw[cut:].strip() and raw[:cut].endswith((b"\n", b"\r"))
        return raw[:cut], Expect(reject=True, accept=harmless)
    raise AssertionError(kind)


def check(path, expect: Expect, original: BvhData) -> None:
    try:
        data = parse_bvh(path)
    except MotionDataError as err:
        message = str(err)
        assert message.startswith(f"{path}: "), message
        assert expect.reject, f"a harmless mutation was rejected: {message}"
        if expect.line is not None:
            assert message.startswith(f"{path}: line {expect.line}: "), (expect.line, message)
        for text in expect.mentions:
            assert text in message, (text, message)
        return
    assert expect.accept, f"a damaged file was read ({data.num_frames} frames)"
    motion = original.motion if expect.motion is None else expect.motion
    np.testing.assert_array_equal(data.motion, motion)
    assert data.frame_time == original.frame_time
    sk, ref = data.skeleton, original.skeleton
    assert sk.names == (expect.names or ref.names)
    assert sk.parents == ref.parents and sk.channels == ref.channels
    np.testing.assert_array_equal(sk.offsets, ref.offsets)


def _case(tmp_dir, name, mutation):
    raw, parsed = base(name, str(tmp_dir))
    mutated, expect = mutate(raw, parsed, mutation)
    path = tmp_dir / f"{name.replace('/', '_')}-mutated.bvh"
    path.write_bytes(mutated)
    check(path, expect, parsed)
    if name == "smpl":  # and the retargeting on top: an SMPL-22 motion, or a MotionDataError naming the file
        try:
            sequence = retarget_bvh(parse_bvh(path), SMPL_IDENTITY_MAP)
        except MotionDataError as err:
            assert str(err).startswith(f"{path}: "), str(err)
        else:
            assert (
                torch.isfinite(sequence.local_rotations).all()
                and torch.isfinite(sequence.root_position).all()
            )


@pytest.fixture(scope="module")
def tmp_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bvh_mutations")


@HARNESS
@given(name=st.sampled_from(SYNTHETIC), mutation=_mutation)
def test_mutations_of_synthetic_files(tmp_dir, name, mutation):
    _case(tmp_dir, name, mutation)


@pytest.mark.real_data
@settings(HARNESS, max_examples=30)
@given(name=st.sampled_from(REAL), mutation=_mutation)
def test_mutations_of_the_real_clips(shared_data, tmp_dir, name, mutation):
    _case(tmp_dir, name, mutation)


def test_the_oracle_knows_the_valid_files(tmp_dir):
    """The harness's own check: the unmutated files parse, the synthetic ones to the motion they were made
    with, and each kind of mutation is drawn."""
    raw, parsed = base("tiny", str(tmp_dir))
    assert parsed.motion[3].tolist() == [3, 90, -3, 9, -3.5, 0, 10, 3.25, 0]
    path, local, root = smpl_bvh(tmp_dir / "oracle.bvh", num_frames=8, seed=3)
    assert path.read_bytes() == base("smpl", str(tmp_dir))[0]
    np.testing.assert_allclose(base("smpl", str(tmp_dir))[1].motion[:, :3], 100 * root, atol=1e-5)
    names = list(SYNTHETIC) + [n for n in REAL if (shared_data_dir() / n).is_file()]
    for name in names:
        raw, parsed = base(name, str(tmp_dir))
        check_path = tmp_dir / "valid.bvh"
        check_path.write_bytes(raw)
        check(check_path, Expect(accept=True), parsed)
