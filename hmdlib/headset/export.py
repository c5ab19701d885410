"""Writing a generated body: BVH (Blender, game engines) and npz, and reading the BVH back with hmdlib's
own reader to check it.

**BVH.** The SMPL-22 skeleton with the SMPL mean rest offsets (:class:`hmdlib.skeleton.Skeleton`), joints
named as :data:`hmdlib.skeleton.JOINT_NAMES`, nested depth-first from the pelvis; the root has
``Xposition Yposition Zposition`` (the pelvis's world position) and every joint three rotation channels of
its parent-relative rotation ``Omega_j`` as intrinsic Euler angles in degrees, ``Zrotation Xrotation
Yrotation`` by default (``R = R_Z R_X R_Y``; ``order="ZYX"`` gives ``R_Z R_Y R_X``), the BVH reading of
:mod:`hmdlib.data.bvh_parser` and Blender's importer. The axes are hmdlib's (Y up, the body facing +Z at the
start); Blender's BVH import with its defaults (forward -Z, up Y) stands it up in Blender's Z-up world.
Units: metres (``units="m"``, Blender's import scale 1) or centimetres (``"cm"``, as most BVH files).
Leaves (feet, head, wrists) get an ``End Site`` for display only. Angles are written with 6 decimals:
the joints read back within about 1e-5 m (:func:`bvh_round_trip_error`).

**npz** (``np.savez``, :data:`NPZ_FORMAT`): ``global_poses`` [M, 22, 4, 4], ``joint_positions`` [M, 22, 3],
``local_rotations`` [M, 22, 3, 3], ``root_position`` [M, 3], ``times`` [M] (s, float64: float32 would be
0.2 ms coarse after an hour), ``fps``, ``input_poses`` [M, 3, 4, 4] (the calibrated head and wrists fed to
the model), ``input_valid`` and ``input_held`` [M, 3] (tracked / held, :mod:`hmdlib.headset.calibration`),
``joint_names``, ``parents``, ``rest_joints`` [22, 3], ``format``, ``convention``, ``model``; the other
float arrays are float32.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import roma
import torch

from hmdlib.atomic_write import atomic_open, atomic_write_text
from hmdlib.errors import ConfigError
from hmdlib.geometry import so3
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton, global_to_local_rotations

Tensor = torch.Tensor

__all__ = ["write_bvh", "read_bvh_joints", "bvh_round_trip_error", "write_stream_npz", "NPZ_FORMAT", "UNITS"]

NPZ_FORMAT = "hmdlib-stream-v1"
UNITS = {"m": 1.0, "cm": 100.0}
"""File units per metre."""
_ORDERS = ("ZXY", "ZYX")
_END_SITES = {
    "left_foot": (0.0, -0.02, 0.10),
    "right_foot": (0.0, -0.02, 0.10),
    "head": (0.0, 0.15, 0.03),
    "left_wrist": (0.09, 0.0, 0.0),
    "right_wrist": (-0.09, 0.0, 0.0),
}


def _check_poses(poses) -> Tensor:
    poses = torch.as_tensor(poses, dtype=torch.float64)
    if poses.ndim != 4 or tuple(poses.shape[1:]) != (NUM_JOINTS, 4, 4) or poses.shape[0] < 1:
        raise HeadsetInputError(
            f"global poses must have shape [M, 22, 4, 4] with M >= 1, got {tuple(poses.shape)}"
        )
    if not torch.isfinite(poses).all():
        raise HeadsetInputError("global poses contain NaN or inf")
    return poses


def _depth_first() -> list[int]:
    order: list[int] = []

    def visit(j: int) -> None:
        order.append(j)
        for c in range(NUM_JOINTS):
            if PARENTS[c] == j:
                visit(c)

    visit(0)
    return order


def write_bvh(
    path: str | Path,
    global_poses,
    fps: float,
    units: str = "m",
    order: str = "ZXY",
    skeleton: Skeleton | None = None,
) -> Path:
    """Write global SMPL-22 poses [M, 22, 4, 4] (metres) as a BVH file at ``fps`` (module docstring),
    atomically (:mod:`hmdlib.atomic_write`). The bone lengths are the skeleton's (default: the SMPL mean),
    the poses' rotations and root position are kept, so bodies made by this skeleton's forward kinematics
    (every hmdlib model's) come back exactly."""
    poses = _check_poses(global_poses)
    if units not in UNITS:
        raise ConfigError(f"write_bvh: units must be one of {', '.join(UNITS)}, got {units!r}")
    if order not in _ORDERS:
        raise ConfigError(f"write_bvh: order must be one of {', '.join(_ORDERS)}, got {order!r}")
    if not (fps > 0):
        raise ConfigError(f"write_bvh: fps must be positive, got {fps}")
    skeleton = skeleton or Skeleton.smpl_mean()
    scale = UNITS[units]
    offsets = skeleton.offsets.double().numpy() * scale
    local = global_to_local_rotations(poses[..., :3, :3], skeleton)
    angles = roma.rotmat_to_euler(order, local, degrees=True).numpy()  # [M, 22, 3] intrinsic
    root = poses[:, 0, :3, 3].numpy() * scale
    joints = _depth_first()
    channels = " ".join(f"{a}rotation" for a in order)
    out = io.StringIO()
    out.write("HIERARCHY\n")

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        kind = "ROOT" if j == 0 else "JOINT"
        out.write(f"{pad}{kind} {JOINT_NAMES[j]}\n{pad}{{\n")
        o = (0.0, 0.0, 0.0) if j == 0 else offsets[j]
        out.write(f"{pad}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}\n")
        if j == 0:
            out.write(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {channels}\n")
        else:
            out.write(f"{pad}  CHANNELS 3 {channels}\n")
        children = [c for c in range(NUM_JOINTS) if PARENTS[c] == j]
        for c in children:
            emit(c, depth + 1)
        if not children:
            e = np.asarray(_END_SITES.get(JOINT_NAMES[j], (0.0, 0.05, 0.0))) * scale
            out.write(
                f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}\n{pad}  }}\n"
            )
        out.write(f"{pad}}}\n")

    emit(0, 0)
    M = poses.shape[0]
    out.write(f"MOTION\nFrames: {M}\nFrame Time: {1.0 / fps:.8f}\n")
    values = np.concatenate([root, angles[:, joints].reshape(M, -1)], 1)
    np.savetxt(out, values, fmt="%.6f")
    return atomic_write_text(path, out.getvalue())


def read_bvh_joints(path: str | Path, units: str = "m") -> tuple[np.ndarray, np.ndarray]:
    """Read a BVH written by :func:`write_bvh` with hmdlib's reader (:func:`hmdlib.data.bvh_parser.parse_bvh`,
    :func:`~hmdlib.data.bvh_parser.bvh_forward_kinematics`) -> global rotations [M, 22, 3, 3] and positions
    [M, 22, 3] (metres) in SMPL joint order (matched by name)."""
    from hmdlib.data.bvh_parser import bvh_forward_kinematics, parse_bvh

    if units not in UNITS:
        raise ConfigError(f"read_bvh_joints: units must be one of {', '.join(UNITS)}, got {units!r}")
    data = parse_bvh(path)
    R, p = bvh_forward_kinematics(data, scale=1.0 / UNITS[units])
    try:
        index = [data.skeleton.index(name) for name in JOINT_NAMES]
    except ValueError:
        raise HeadsetInputError(f"{path}: not an SMPL-22 BVH (joints {data.skeleton.names})") from None
    return R[:, index], p[:, index]


def bvh_round_trip_error(path: str | Path, global_poses, units: str = "m") -> tuple[float, float]:
    """Largest joint position error (m) and rotation error (rad) between a BVH file read back by hmdlib's
    reader and the poses it was written from."""
    poses = _check_poses(global_poses)
    R, p = read_bvh_joints(path, units)
    if R.shape[0] != poses.shape[0]:
        raise HeadsetInputError(f"{path}: {R.shape[0]} frames, the poses have {poses.shape[0]}")
    position = float(np.abs(p - poses[..., :3, 3].numpy()).max())
    angle = so3.geodesic_angle(torch.from_numpy(R), poses[..., :3, :3])
    return position, float(angle.max())


def write_stream_npz(path: str | Path, global_poses, fps: float, **extra) -> Path:
    """Write the body and what made it as ``.npz`` (module docstring), atomically. extra: the optional
    entries (``times``, ``input_poses``, ``input_valid``, ``input_held``, ``convention``, ``model``)."""
    poses = _check_poses(global_poses)
    skeleton = Skeleton.smpl_mean()
    arrays = {
        "format": np.array(NPZ_FORMAT),
        "global_poses": poses.float().numpy(),
        "joint_positions": poses[..., :3, 3].float().numpy(),
        "local_rotations": global_to_local_rotations(poses[..., :3, :3]).float().numpy(),
        "root_position": poses[:, 0, :3, 3].float().numpy(),
        "fps": np.array(float(fps)),
        "joint_names": np.array(JOINT_NAMES),
        "parents": np.array(PARENTS, dtype=np.int64),
        "rest_joints": skeleton.rest_joints.float().numpy(),
    }
    for key, value in extra.items():
        if isinstance(value, torch.Tensor) and key == "times":
            value = value.double().numpy()  # float32: about 0.2 ms steps after an hour
        elif isinstance(value, torch.Tensor):
            value = value.numpy() if value.dtype == torch.bool else value.float().numpy()
        arrays[key] = np.asarray(value)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)
