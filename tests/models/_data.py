"""Small motion data for the model tests: smooth random motion through the real preprocessing.

Uses ``hmdlib.data.synthetic.prepare_synthetic``-like data without depending on the synthetic world: a few
sequences of sinusoidal joint rotations and a walking root, windowed by ``prepare_sequences``.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch

from hmdlib.data.datasets import prepare_sequences
from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.geometry import so3


def smooth_sequence(num_frames: int, seed: int, fps: float = 30.0) -> MotionSequence:
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames)[:, None, None] / fps
    amp = rng.uniform(0.05, 0.4, size=(1, 22, 3))
    freq = rng.uniform(0.3, 1.5, size=(1, 22, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, 22, 3))
    phi = amp * np.sin(2 * np.pi * freq * t + phase)
    phi[:, 0, 1] += 0.3 * t[:, 0, 0]  # the root turns slowly
    root = np.stack(
        [0.5 * np.sin(0.2 * t[:, 0, 0]), 0.9 + 0.02 * np.sin(3 * t[:, 0, 0]), 0.8 * t[:, 0, 0]], -1
    )
    return MotionSequence(
        name=f"smooth_{seed}",
        local_rotations=so3.exp(torch.as_tensor(phi, dtype=torch.float32)),
        root_position=torch.as_tensor(root, dtype=torch.float32),
        fps=fps,
        provenance=Provenance(source="test", dataset="test", licence="MIT (generated)", source_fps=fps),
    )


@functools.lru_cache(maxsize=4)
def tiny_data(num_sequences: int = 6, num_frames: int = 200, frame: str = "pelvis"):
    """A PreparedData of a few hundred training windows (L = 16) and a few test windows (L = 64)."""
    sequences = [smooth_sequence(num_frames, seed) for seed in range(num_sequences)]
    return prepare_sequences(sequences, frame=frame, test_fraction=0.2, validation_fraction=0.2)


@functools.lru_cache(maxsize=4)
def tiny_training_data(num_train: int = 24, num_validation: int = 8):
    """:func:`tiny_data` cut to a few windows, so that an epoch takes a fraction of a second."""
    data = tiny_data()
    return dataclasses.replace(
        data,
        train=data.train.subset(torch.arange(num_train)),
        validation=data.validation.subset(torch.arange(num_validation)),
        manifest_hash=f"{data.manifest_hash}-{num_train}-{num_validation}",
    )
