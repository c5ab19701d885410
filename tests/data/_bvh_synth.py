"""Tiny generated BVH files for the importer tests (no real data is ever copied into the repo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hmdlib.geometry import so3
from hmdlib.skeleton import JOINT_NAMES, PARENTS, REST_JOINTS


def write_bvh(
    path: Path, names, parents, offsets, channels, motion, frame_time=1 / 30, end_sites=None
) -> Path:
    """Write a BVH: channels[j] lists joint j's channel names; motion [T, sum(len(channels))] holds the
    channels joint by joint in the order of ``names`` (written out in the file's depth-first order)."""
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(len(names))}
    lines = ["HIERARCHY"]
    order = []

    def emit(j, depth):
        pad = "  " * depth
        order.append(j)
        lines.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in offsets[j])}")
        lines.append(f"{pad}  CHANNELS {len(channels[j])} {' '.join(channels[j])}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 0 1", pad + "  }"])
        lines.append(pad + "}")

    emit(0, 0)
    start = np.cumsum([0] + [len(c) for c in channels])
    motion = np.asarray(motion)[:, np.concatenate([np.arange(start[j], start[j + 1]) for j in order])]
    lines += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {frame_time:.7f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    path.write_text("\n".join(lines) + "\n")
    return path


def smpl_bvh(path: Path, num_frames: int = 20, seed: int = 0, scale_cm: float = 100.0, order: str = "ZXY"):
    """A BVH of the SMPL-22 skeleton itself (names = SMPL names, rest = SMPL T-pose, centimetres).

    Returns (path, local rotations [T, 22, 3, 3] float64, root positions [T, 3] metres).
    """
    rng = np.random.default_rng(seed)
    offsets = REST_JOINTS.copy()
    offsets[1:] = REST_JOINTS[1:] - REST_JOINTS[list(PARENTS[1:])]
    offsets *= scale_cm
    angles = rng.uniform(-50, 50, size=(num_frames, 22, 3))
    root = np.column_stack(
        [rng.uniform(-1, 1, num_frames), 0.9 + 0.05 * rng.standard_normal(num_frames), np.zeros(num_frames)]
    )
    rot_ch = [f"{a}rotation" for a in order]
    channels = [["Xposition", "Yposition", "Zposition", *rot_ch]] + [rot_ch] * 21
    motion = np.concatenate([root[:, None] * scale_cm, angles[:, :1]], -1).reshape(num_frames, 6)
    motion = np.concatenate([motion, angles[:, 1:].reshape(num_frames, -1)], 1)
    write_bvh(path, JOINT_NAMES, PARENTS, offsets, channels, motion)
    local = so3.euler_to_matrix(order, torch.from_numpy(angles), degrees=True).numpy()
    return path, local, root


def tiny_bvh_text(frames: int = 2, values: str | None = None) -> str:
    """A two-joint BVH as text (root with 6 channels, one child with 3)."""
    rows = values if values is not None else "\n".join("0 90 0 0 0 0 10 0 0" for _ in range(frames))
    return (
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "  JOINT Spine\n  {\n    OFFSET 0 10 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n"
        "    End Site\n    {\n      OFFSET 0 5 0\n    }\n  }\n}\n"
        f"MOTION\nFrames: {frames}\nFrame Time: 0.0333333\n{rows}\n"
    )
