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

import zipfile
from pathlib import Path

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3
from hmdlib.skeleton import NUM_JOINTS, Skeleton

__all__ = ["AMASS_LICENCE", "POSE_WIDTHS", "Z_UP_TO_Y_UP", "load_amass_npz"]

AMASS_LICENCE = "AMASS (non-commercial research)"

POSE_WIDTHS = {66: "SMPL body only", 72: "SMPL", 156: "SMPL+H", 165: "SMPL-X"}
"""Accepted widths of ``poses``; the first 66 numbers are the 22 body joints in all of them."""

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation by -90 deg about X: ``(x, y, z) -> (x, z, -y)``, AMASS's Z-up world to hmdlib's Y-up."""

_FRAMERATE_KEYS = ("mocap_framerate", "mocap_frame_rate")


def _fail(path, message: str) -> MotionDataError:
    return MotionDataError(f"{path}: {message}")


def load_amass_npz(
    path: str | Path, dataset: str = "amass", skeleton: Skeleton | None = None, name: str | None = None
) -> MotionSequence:
    """Read one AMASS ``.npz`` as a :class:`MotionSequence` at the source frame rate (module docstring).

    dataset: provenance tag, ``"amass"`` or ``"amass/<DATASET>"`` (set by the directory importer).
    -> local_rotations [T, 22, 3, 3], root_position [T, 3] (world pelvis, metres, Y up)
    Raises :class:`MotionDataError` naming the file for missing keys, wrong shapes, NaN/inf, or a
    missing or non-positive frame rate.
    """
    path = Path(path)
    skeleton = skeleton or Skeleton.smpl_mean()
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            missing = [k for k in ("poses", "trans") if k not in keys]
            if missing:
                raise _fail(
                    path, f"missing key(s) {missing} (found {sorted(keys)}); not an AMASS motion file"
                )
            rate_key = next((k for k in _FRAMERATE_KEYS if k in keys), None)
            if rate_key is None:
                raise _fail(
                    path, f"missing frame rate: none of {list(_FRAMERATE_KEYS)} (found {sorted(keys)})"
                )
            poses = np.asarray(data["poses"], dtype=np.float64)
            trans = np.asarray(data["trans"], dtype=np.float64)
            fps = np.asarray(data[rate_key], dtype=np.float64)
    except MotionDataError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise _fail(path, f"cannot read as .npz ({exc})") from exc
    if fps.size != 1 or not np.isfinite(fps.item()) or fps.item() <= 0:
        raise _fail(path, f"{rate_key} must be one positive finite number, got {fps.tolist()}")
    fps = float(fps.item())
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        widths = ", ".join(f"{w} ({n})" for w, n in POSE_WIDTHS.items())
        raise _fail(path, f"'poses' must have shape [T, W] with W one of {widths}; got {poses.shape}")
    T = poses.shape[0]
    if T == 0:
        raise _fail(path, "'poses' has no frames")
    if trans.shape != (T, 3):
        raise _fail(path, f"'trans' must have shape ({T}, 3) to match 'poses', got {trans.shape}")
    body = poses[:, : 3 * NUM_JOINTS]
    bad = ~(np.isfinite(body).all(1) & np.isfinite(trans).all(1))
    if bad.any():
        raise _fail(
            path, f"NaN or inf in 'poses' or 'trans' ({int(bad.sum())} frames, first {int(np.argmax(bad))})"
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
