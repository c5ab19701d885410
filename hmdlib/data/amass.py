"""Import AMASS ``.npz`` sequences (SMPL+H and SMPL-X layouts) as :class:`MotionSequence`.

An AMASS file holds ``poses`` [T, 156] (SMPL+H) or [T, 165] (SMPL-X) axis-angle vectors, root first
then the body joints in SMPL order, so ``poses[:, :66]`` is the SMPL-22 body in both layouts; ``trans``
[T, 3] metres; and ``mocap_framerate`` (``mocap_frame_rate`` in newer SMPL-X files). Its world is
**Z up**. SMPL rotates the body about its rest pelvis joint ``J_0`` and then adds ``trans``, so the
pelvis sits at ``J_0 + trans`` in that world.

Conversion to hmdlib's Y-up world: rotate the world by -90 deg about X, ``A (x, y, z) = (x, z, -y)``:

    R_root' = A R_root,    pelvis' = A (J_0 + trans),    other local rotations unchanged.

``J_0`` is the mean-shape rest pelvis of :class:`hmdlib.skeleton.Skeleton` (the body shape ``betas``
is not used: every sequence is put on the mean skeleton). AMASS has its floor at z = 0, which becomes
y = 0; heights are kept as they are.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence, Provenance, check_source_fps
from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3
from hmdlib.skeleton import NUM_JOINTS, Skeleton

FINGERPRINT_MODULES = ("hmdlib.geometry.so3",)
"""Modules outside hmdlib.data whose code decides this one's numbers: part of the real-data cache key
(:func:`hmdlib.data.cache.code_fingerprint`), so that editing them rebuilds imported data."""

__all__ = [
    "AMASS_LICENCE",
    "POSE_WIDTHS",
    "Z_UP_TO_Y_UP",
    "MAX_ROTATION_ANGLE",
    "MAX_TRANSLATION",
    "load_amass_npz",
]

AMASS_LICENCE = "AMASS (non-commercial research)"

POSE_WIDTHS = {66: "SMPL body only", 72: "SMPL", 156: "SMPL+H", 165: "SMPL-X"}
"""Accepted widths of ``poses``; the first 66 numbers are the 22 body joints in all of them."""

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation by -90 deg about X: ``(x, y, z) -> (x, z, -y)``, AMASS's Z-up world to hmdlib's Y-up."""

_FRAMERATE_KEYS = ("mocap_framerate", "mocap_frame_rate")

MAX_ROTATION_ANGLE = 8 * math.pi
"""Radians: the largest axis-angle norm accepted in the body's ``poses`` (four full turns). Solvers write
``|phi| <= pi`` (``2 pi`` unwrapped); anything far beyond is a corrupt value, whose rotation float64 would
still compute but no longer mean."""

MAX_TRANSLATION = 1e4
"""Metres: the largest ``|trans|`` coordinate accepted (AMASS captures span a few metres)."""

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip's first entry, or an empty zip's end record
_NPY_MAGIC = b"\x93NUMPY"


def _fail(path, message: str) -> MotionDataError:
    return MotionDataError(f"{path}: {message}")


def _open_npz(path: Path):
    """``np.load`` of a file checked to be a zip archive first, so that numpy never falls back to its pickle
    loader (whose error advises loading "unsafely"); every failure is a MotionDataError naming the file."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from exc
    if not head:
        raise _fail(path, "empty file (0 bytes): not a valid .npz")
    if not head.startswith(_ZIP_MAGIC):
        if len(head) < 4 and any(m.startswith(head) for m in _ZIP_MAGIC):
            raise _fail(path, f"truncated: {len(head)} bytes, not a valid .npz (a zip archive)")
        if head.startswith(_NPY_MAGIC):
            raise _fail(path, "a single .npy array, not a valid .npz archive of named arrays")
        raise _fail(path, f"not a valid .npz (a .npz is a zip archive; this file starts with {head[:4]!r})")
    try:
        return np.load(path, allow_pickle=False)
    except zipfile.BadZipFile as exc:
        raise _fail(
            path,
            "not a valid .npz: truncated or damaged zip archive (its directory at the end of the file is "
            f"missing or unreadable; was the file cut short?) ({exc})",
        ) from exc
    except Exception as exc:  # a damaged zip header raises struct, Unicode, NotImplemented... errors
        raise _fail(path, f"not a valid .npz: damaged zip archive ({type(exc).__name__}: {exc})") from exc


def _member(archive, key: str, path: Path) -> np.ndarray:
    """One array of the archive, as float64: a damaged, pickled or non-numeric member names its key."""
    try:
        value = archive[key]
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "bject arrays" in str(exc):
            raise _fail(
                path,
                f"{key!r} holds Python objects (a pickled array); hmdlib reads numbers only, never pickles",
            ) from exc
        raise _fail(path, f"{key!r}: damaged array in the archive ({exc})") from exc
    except Exception as exc:  # CRC mismatch, truncated member, bad compression, ...
        raise _fail(
            path, f"{key!r}: damaged or truncated data in the archive ({type(exc).__name__}: {exc})"
        ) from exc
    if value.dtype.kind not in "iuf":
        raise _fail(
            path, f"{key!r} must hold real numbers, got dtype {value.dtype} (shape {list(value.shape)})"
        )
    return value.astype(np.float64, copy=False)


def load_amass_npz(
    path: str | Path, dataset: str = "amass", skeleton: Skeleton | None = None, name: str | None = None
) -> MotionSequence:
    """Read one AMASS ``.npz`` as a :class:`MotionSequence` at the source frame rate (module docstring).

    dataset: provenance tag, ``"amass"`` or ``"amass/<DATASET>"`` (set by the directory importer).
    -> local_rotations [T, 22, 3, 3], root_position [T, 3] (world pelvis, metres, Y up)
    Raises :class:`MotionDataError` naming the file (and the key where one is at fault) for: a file that is
    empty, truncated, damaged or not a zip (``.npz``) archive, an archive with no arrays; a missing
    ``poses`` / ``trans`` / frame rate; a member that is damaged, pickled or not real numbers; a pose width
    other than :data:`POSE_WIDTHS`, no frames, a ``trans`` not [T, 3]; NaN/inf in the body's poses or in
    ``trans``, an axis-angle norm above :data:`MAX_ROTATION_ANGLE`, a ``|trans|`` above
    :data:`MAX_TRANSLATION`; a frame rate that is not one number in
    :data:`hmdlib.data.motion.SOURCE_FPS_RANGE`. Other keys (``betas``, ``gender``, the hands' poses) are
    not read, so damage there does not matter.
    """

    path = Path(path)
    skeleton = skeleton or Skeleton.smpl_mean()
    with _open_npz(path) as data:
        keys = list(data.files)
        if not keys:
            raise _fail(path, "empty .npz archive: it holds no arrays")
        missing = [k for k in ("poses", "trans") if k not in keys]
        if missing:
            raise _fail(path, f"missing key(s) {missing} (found {sorted(keys)}); not an AMASS motion file")
        rate_key = next((k for k in _FRAMERATE_KEYS if k in keys), None)
        if rate_key is None:
            raise _fail(path, f"missing frame rate: none of {list(_FRAMERATE_KEYS)} (found {sorted(keys)})")
        poses = _member(data, "poses", path)
        trans = _member(data, "trans", path)
        fps = _member(data, rate_key, path)
        for other in (k for k in _FRAMERATE_KEYS if k in keys and k != rate_key):
            second = _member(data, other, path)  # both spellings: they must agree, or which one is right?
            if second.size != 1 or fps.size != 1 or float(second.item()) != float(fps.item()):
                raise _fail(
                    path, f"{rate_key!r} and {other!r} disagree ({fps.tolist()} and {second.tolist()})"
                )
    if fps.size != 1:
        raise _fail(path, f"{rate_key!r} must be one number, got shape {list(fps.shape)}")
    fps = check_source_fps(fps.item(), f"{path}: {rate_key!r}")
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        widths = ", ".join(f"{w} ({n})" for w, n in POSE_WIDTHS.items())
        raise _fail(path, f"'poses' must have shape [T, W] with W one of {widths}; got {poses.shape}")
    T = poses.shape[0]
    if T == 0:
        raise _fail(path, "'poses' has no frames")
    if trans.shape != (T, 3):
        raise _fail(path, f"'trans' must have shape ({T}, 3) to match 'poses', got {trans.shape}")
    body = poses[:, : 3 * NUM_JOINTS]
    for key, values in (("poses", body), ("trans", trans)):
        bad = ~np.isfinite(values).all(1)
        if bad.any():
            raise _fail(path, f"NaN or inf in {key!r} ({int(bad.sum())} frames, first {int(np.argmax(bad))})")
    angle = np.linalg.norm(body.reshape(T, NUM_JOINTS, 3), axis=-1).max(1)
    if (angle > MAX_ROTATION_ANGLE).any():
        first = int(np.argmax(angle > MAX_ROTATION_ANGLE))
        raise _fail(
            path,
            f"'poses': axis-angle norm {angle[first]:.4g} rad at frame {first}, above MAX_ROTATION_ANGLE = "
            f"{MAX_ROTATION_ANGLE:.4g} (a corrupt value)",
        )
    far = np.abs(trans).max(1) > MAX_TRANSLATION
    if far.any():
        first = int(np.argmax(far))
        raise _fail(
            path,
            f"'trans' {trans[first].tolist()} at frame {first} is beyond MAX_TRANSLATION = {MAX_TRANSLATION:g} m",
        )

    R = so3.exp(torch.from_numpy(body.reshape(T, NUM_JOINTS, 3)))  # [T, 22, 3, 3] float64
    A = torch.from_numpy(Z_UP_TO_Y_UP)
    R[:, 0] = A @ R[:, 0]
    j0 = skeleton.rest_joints[0].double()
    root = (torch.from_numpy(trans) + j0) @ A.T
    return MotionSequence(
        name=name or path.stem,
        local_rotations=R.float().contiguous(),
        root_position=root.float().contiguous(),
        fps=fps,
        provenance=Provenance(source=str(path), dataset=dataset, licence=AMASS_LICENCE, source_fps=fps),
        skeleton=skeleton,
    )
