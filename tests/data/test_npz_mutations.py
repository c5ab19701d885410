"""A mutation harness for the AMASS ``.npz`` importer (issue 11): hypothesis applies one random mutation to a
valid file, either to its bytes (a byte flipped, a range zeroed or overwritten, bytes cut, deleted or
inserted) or to its arrays (a key removed, renamed or retyped, a value set to NaN, inf, an extreme or an
ordinary number), and :func:`load_amass_npz` must either accept the file with the right motion or reject it
with a :class:`MotionDataError` naming the file (and the key at fault); never another exception, never a
silently different motion.

"The right motion" for a byte mutation is the original file's motion, bit for bit (zip's CRC-32 catches any
damage to an array that is read; damage elsewhere is harmless). For an array mutation it is the motion the
documented rules (docs/data.md, "What each importer accepts") give for the mutated arrays, computed here
independently (scipy's rotation vectors, the Z-up -> Y-up map written out); the rules also decide whether the
file must be accepted at all. The valid files: two synthetic ones this test makes (SMPL+H, plain zip; SMPL-X,
compressed, 100 Hz) and, where ../shared/data is present, the two real AMASS samples.
"""

from __future__ import annotations

import functools
import io
import math
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hmdlib.data.amass import MAX_ROTATION_ANGLE, MAX_TRANSLATION, POSE_WIDTHS, load_amass_npz
from hmdlib.data.datasets import SOURCE_FPS_RANGE
from hmdlib.errors import MotionDataError
from hmdlib.skeleton import REST_JOINTS
from tests.conftest import shared_data_dir

RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
REQUIRED = ("poses", "trans", *RATE_KEYS)
REAL = ("amass_repo_amass_sample.npz", "hbp_amass_sample_v2020.npz")
HARNESS = settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _synthetic(width: int, rate_key: str, fps: float, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = 12
    return {
        "poses": 0.5 * rng.standard_normal((T, width)),
        "trans": rng.standard_normal((T, 3)),
        rate_key: np.array(fps),
        "betas": rng.standard_normal(16),
        "gender": np.array("neutral"),
    }


@functools.cache
def base(name: str) -> tuple[dict[str, np.ndarray], bytes]:
    """(arrays, file bytes) of one valid file."""
    if name in REAL:
        raw = (shared_data_dir() / "amass" / name).read_bytes()
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}, raw
    arrays = {
        "smplh": lambda: _synthetic(156, "mocap_framerate", 120.0, 0),
        "smplx-compressed": lambda: _synthetic(165, "mocap_frame_rate", 100.0, 1),
    }[name]()
    return arrays, _save(arrays, compressed=name.endswith("compressed"))


def _save(arrays: dict[str, np.ndarray], compressed: bool = False) -> bytes:
    buffer = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    return buffer.getvalue()


def expected_motion(arrays: dict[str, np.ndarray]):
    """The documented rules applied to ``arrays``: ``(None, key)`` when the file must be rejected (``key``:
    the one at fault, if one is), else ``(fps, local rotations [T, 22, 3, 3], root [T, 3])``."""
    for key in ("poses", "trans"):
        if key not in arrays:
            return None, key
    rate_key = next((k for k in RATE_KEYS if k in arrays), None)
    if rate_key is None:
        return None, "mocap_framerate"
    for key in ("poses", "trans", rate_key):
        if arrays[key].dtype.kind not in "iuf":
            return None, key
    poses, trans = arrays["poses"].astype(np.float64), arrays["trans"].astype(np.float64)
    rate = arrays[rate_key].astype(np.float64)
    if rate.size != 1 or not (SOURCE_FPS_RANGE[0] <= rate.item() <= SOURCE_FPS_RANGE[1]):
        return None, rate_key
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS or poses.shape[0] == 0:
        return None, "poses"
    T = poses.shape[0]
    if trans.shape != (T, 3):
        return None, "trans"
    body = poses[:, :66].reshape(T, 22, 3)
    if not np.isfinite(body).all() or np.linalg.norm(body, axis=-1).max() > MAX_ROTATION_ANGLE:
        return None, "poses"
    if not np.isfinite(trans).all() or np.abs(trans).max() > MAX_TRANSLATION:
        return None, "trans"
    local = Rotation.from_rotvec(body.reshape(-1, 3)).as_matrix().reshape(T, 22, 3, 3)
    z_up_to_y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # (x, y, z) -> (x, z, -y)
    local[:, 0] = z_up_to_y_up @ local[:, 0]
    root = (trans + np.asarray(REST_JOINTS[0], dtype=np.float64)) @ z_up_to_y_up.T
    return rate.item(), local, root


def check(path, expectation, key_at_fault=None, may_reject=False):
    """Load ``path``: accepted only where ``expectation`` is a motion and then with exactly that motion;
    rejected only with a MotionDataError naming the file (and ``key_at_fault``). ``may_reject``: a valid
    motion may still be rejected (damaged bytes). -> the error message, or None when accepted."""
    try:
        seq = load_amass_npz(path)
    except MotionDataError as err:
        message = str(err)
        assert message.startswith(f"{path}: "), message
        assert "allow_pickle" not in message and "unsafe" not in message, message
        assert may_reject or expectation[0] is None, f"valid file rejected: {message}"
        if key_at_fault is not None:
            assert repr(key_at_fault) in message, (key_at_fault, message)
        return message
    fps, local, root = expectation
    assert fps is not None, f"invalid file accepted (expected a rejection naming {key_at_fault!r})"
    assert seq.fps == fps
    np.testing.assert_allclose(seq.local_rotations.double().numpy(), local, atol=1e-6, rtol=0)
    np.testing.assert_allclose(seq.root_position.double().numpy(), root, atol=1e-5, rtol=1e-6)
    return None


# -- byte mutations -----------------------------------------------------------------------------------------
_byte_mutation = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
    st.tuples(st.just("flip-end"), st.integers(1, 400), st.integers(1, 255)),  # the zip's directory
    st.tuples(st.just("flip-start"), st.integers(0, 120), st.integers(1, 255)),  # the first local header
    st.tuples(st.just("zero"), st.floats(0, 1, exclude_max=True), st.integers(1, 16)),
    st.tuples(st.just("garble"), st.floats(0, 1, exclude_max=True), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("cut"), st.floats(0, 1, exclude_max=True)),
    st.tuples(st.just("delete"), st.floats(0, 1, exclude_max=True), st.integers(1, 32)),
    st.tuples(st.just("insert"), st.floats(0, 1, exclude_max=True), st.binary(min_size=1, max_size=16)),
)


def mutate_bytes(raw: bytes, mutation) -> bytes:
    kind, *args = mutation
    data = bytearray(raw)
    n = len(data)
    if kind in ("flip", "flip-end", "flip-start"):
        where, mask = args
        i = int(where * n) if kind == "flip" else (n - where if kind == "flip-end" else where)
        data[i] ^= mask
    elif kind == "zero":
        i = int(args[0] * n)
        data[i : i + args[1]] = bytes(len(data[i : i + args[1]]))
    elif kind == "garble":
        i = int(args[0] * n)
        data[i : i + len(args[1])] = args[1]
    elif kind == "cut":
        return bytes(data[: int(args[0] * n)])
    elif kind == "delete":
        i = int(args[0] * n)
        del data[i : i + args[1]]
    elif kind == "insert":
        i = int(args[0] * n)
        data[i:i] = args[1]
    return bytes(data)


def _byte_case(tmp_dir, name, mutation):
    arrays, raw = base(name)
    mutated = mutate_bytes(raw, mutation)
    path = tmp_dir / f"{name}.npz"
    path.write_bytes(mutated)
    # harmless damage (outside the arrays read) must leave exactly the original motion
    message = check(path, expected_motion(arrays), may_reject=mutated != raw)
    if message is not None and mutation[0] == "cut":  # cut short: the message says so
        assert "empty" in message or "truncated" in message, message


@pytest.fixture(scope="module")
def tmp_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("npz_mutations")


@HARNESS
@given(name=st.sampled_from(["smplh", "smplx-compressed"]), mutation=_byte_mutation)
def test_byte_mutations_of_synthetic_files(tmp_dir, name, mutation):
    _byte_case(tmp_dir, name, mutation)


# -- array mutations ----------------------------------------------------------------------------------------
_VALUES = [float("nan"), float("inf"), -float("inf"), 1e30, -1e300, 0.0, 1.0, -0.7, 25.0, 2500.0, 10.0, 3 * math.pi,
           MAX_ROTATION_ANGLE + 1.0, MAX_TRANSLATION * 2]  # fmt: skip
_RETYPES = ["str", "bool", "complex", "float32", "int64", "uint8", "object", "scalar", "flatten", "transpose",
            "add-axis", "empty", "fewer-frames", "one-column-less", "bytes"]  # fmt: skip
_array_mutation = st.one_of(
    st.tuples(st.just("remove"), st.integers(0, 31)),
    st.tuples(st.just("rename"), st.integers(0, 31), st.sampled_from(["_x", *RATE_KEYS, "poses", "trans", "Poses"])),
    st.tuples(st.just("retype"), st.integers(0, 31), st.sampled_from(_RETYPES)),
    st.tuples(st.just("set"), st.integers(0, 31), st.floats(0, 1, exclude_max=True), st.sampled_from(_VALUES)),
    st.tuples(st.just("add"), st.sampled_from(["extra", "dmpls", "poses_x"])),
)  # fmt: skip


def _retype(a: np.ndarray, how: str) -> np.ndarray:
    """``a`` as another type or shape (unchanged where the conversion does not exist, e.g. text to float)."""
    try:
        return _RETYPE[how](a)
    except (TypeError, ValueError, IndexError):
        return a


_RETYPE = {
    "str": lambda a: a.astype(str),
    "bytes": lambda a: a.astype("S8"),
    "bool": lambda a: a.astype(bool),
    "complex": lambda a: a.astype(complex),
    "float32": lambda a: a.astype(np.float32),
    "int64": lambda a: a.astype(np.int64) if a.dtype.kind in "iuf" and np.isfinite(a).all() else a,
    "uint8": lambda a: (
        a.astype(np.uint8) if a.dtype.kind in "iuf" and (a >= 0).all() and (a < 256).all() else a
    ),
    "object": lambda a: np.array(list(a.reshape(-1)) + [None], dtype=object),
    "scalar": lambda a: np.array(1.0),
    "flatten": lambda a: a.reshape(-1),
    "transpose": lambda a: a.T,
    "add-axis": lambda a: a[None],
    "empty": lambda a: a[:0],
    "fewer-frames": lambda a: a[:-1],
    "one-column-less": lambda a: a[..., :-1] if a.ndim else a,
}


def mutate_arrays(arrays: dict[str, np.ndarray], mutation) -> tuple[dict[str, np.ndarray], str | None]:
    """-> (mutated arrays, the key mutated)"""
    kind, *args = mutation
    out = dict(arrays)
    keys = sorted(out)
    if kind == "add":
        out[args[0]] = np.zeros(3)
        return out, None
    key = keys[args[0] % len(keys)]
    if kind == "remove":
        del out[key]
    elif kind == "rename":
        value = out.pop(key)
        out[key + args[1] if args[1] == "_x" else args[1]] = value
    elif kind == "retype":
        out[key] = _retype(out[key], args[1])
    elif kind == "set":
        _, where, value = args
        a = np.array(out[key], copy=True)
        if a.dtype.kind in "iuf" and a.size:
            if a.dtype.kind != "f":
                a = a.astype(np.float64)
            a.reshape(-1)[int(where * a.size)] = value
            out[key] = a
    return out, key


def _array_case(tmp_dir, name, mutation):
    arrays, _ = base(name)
    mutated, key = mutate_arrays(arrays, mutation)
    path = tmp_dir / f"{name}-arrays.npz"
    path.write_bytes(_save(mutated, compressed=name.endswith("compressed")))
    expectation = expected_motion(mutated)
    fault = expectation[1] if expectation[0] is None else None
    # a removed or retyped key is named; a renamed one is missing under its name
    named = fault if fault is not None and (key in REQUIRED or fault != key) else None
    check(path, expectation, named)


@HARNESS
@given(name=st.sampled_from(["smplh", "smplx-compressed"]), mutation=_array_mutation)
def test_array_mutations_of_synthetic_files(tmp_dir, name, mutation):
    _array_case(tmp_dir, name, mutation)


# -- the real AMASS samples ---------------------------------------------------------------------------------
REAL_HARNESS = settings(HARNESS, max_examples=10)


@pytest.mark.real_data
@REAL_HARNESS
@given(name=st.sampled_from(REAL), mutation=_byte_mutation)
def test_byte_mutations_of_the_real_amass_samples(shared_data, tmp_dir, name, mutation):
    _byte_case(tmp_dir, name, mutation)


@pytest.mark.real_data
@REAL_HARNESS
@given(name=st.sampled_from(REAL), mutation=_array_mutation)
def test_array_mutations_of_the_real_amass_samples(shared_data, tmp_dir, name, mutation):
    _array_case(tmp_dir, name, mutation)


def test_the_oracle_accepts_the_valid_files_and_knows_the_motion(tmp_dir):
    """The harness's own check: every unmutated base file loads, and to the oracle's motion."""
    names = ["smplh", "smplx-compressed"] + [n for n in REAL if (shared_data_dir() / "amass" / n).is_file()]
    for name in names:
        arrays, raw = base(name)
        path = tmp_dir / f"{name}-valid.npz"
        path.write_bytes(raw)
        assert check(path, expected_motion(arrays)) is None
        assert zipfile.is_zipfile(path)
