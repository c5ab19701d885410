"""Small smooth motion sequences for the preprocessing tests (no generator or importer needed)."""

from __future__ import annotations

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.geometry import so3


def toy_sequence(
    num_frames: int, fps: float = 30.0, name: str = "toy", dataset: str = "toy", seed: int = 0
) -> MotionSequence:
    """Random smooth joint rotations (sinusoids in axis-angle), a pelvis walking a curve at ~0.9 m height,
    and two factors: ``frame_index`` (int, the source frame number) and ``phase`` (float)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(num_frames, dtype=torch.float64) / (
        fps if fps > 0 else 1.0
    )  # bad fps: let MotionSequence refuse it
    phase = torch.rand(22, 3, generator=g, dtype=torch.float64) * 6.28
    amp = torch.rand(22, 3, generator=g, dtype=torch.float64) * 0.6
    freq = 0.5 + torch.rand(22, 3, generator=g, dtype=torch.float64) * 2
    phi = amp * torch.sin(freq * t[:, None, None] + phase)
    phi[:, 0, 1] += 0.4 * t  # the body turns slowly, so headings vary along the sequence
    root = torch.stack([torch.sin(0.3 * t), 0.9 + 0.05 * torch.cos(2 * t), 0.8 * t], -1)
    return MotionSequence(
        name=name,
        local_rotations=so3.exp(phi).float(),
        root_position=root.float(),
        fps=fps,
        provenance=Provenance(source=f"memory/{name}", dataset=dataset, licence="MIT", source_fps=fps),
        factors={"frame_index": np.arange(num_frames), "phase": (t.numpy() * 0.7) % 1.0},
    )


def toy_dataset(lengths, fps: float = 30.0, dataset: str = "toy", seed: int = 0) -> list[MotionSequence]:
    return [
        toy_sequence(n, fps=fps, name=f"{dataset}_{i:03d}", dataset=dataset, seed=seed + i)
        for i, n in enumerate(lengths)
    ]
