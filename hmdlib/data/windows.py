"""Windowed views of motion for training and evaluation, without materialising overlapping windows.

A :class:`MotionWindows` stores the frames of its sequences **once** (global SE(3) poses in the world frame and
local rotations), plus, per window, the sequence it comes from, its first frame and its canonical transform
``C`` (:func:`hmdlib.data.preprocess.canonical_transforms`). A batch is a gather of ``B x L`` frames and one
batched matmul ``C @ T``: with stride 4 and L = 16 this stores 4x (L_test = 64: 16x) less than the windows.

Local rotations are parent-relative and so do not change under ``C``, except the root's, which is the
pelvis' global rotation: it is taken from the transformed global poses.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from hmdlib.data.motion import MotionSequence
from hmdlib.data.preprocess import STRIDE, canonical_transforms, check_frame, window_starts
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.geometry import se3
from hmdlib.skeleton import HEAD_AND_HANDS, NUM_JOINTS

Tensor = torch.Tensor

__all__ = ["WindowBatch", "MotionWindows", "RATE_TOLERANCE"]

RATE_TOLERANCE = 0.01
"""Relative spread of frame rates still labelled as one rate."""


@dataclass
class WindowBatch:
    """A batch of windows in each window's canonical frame.

    global_poses: shape=[B, L, 22, 4, 4] float32, ``C @ T`` (canonical frame of the window's final frame)
    local_rotations: shape=[B, L, 22, 3, 3] float32, parent-relative (root = canonical pelvis rotation)
    factors: per-frame latent factors, each shape=[B, L] (synthetic data; empty for real data)
    canonical: shape=[B, 4, 4], the world-to-canonical transforms ``C`` (``inverse(C) @ pose`` is the world)
    window_index: shape=[B] int64, index of each window in its :class:`MotionWindows`
    """

    global_poses: Tensor
    local_rotations: Tensor
    factors: dict[str, Tensor] = field(default_factory=dict)
    canonical: Tensor | None = None
    window_index: Tensor | None = None

    def __len__(self) -> int:
        return int(self.global_poses.shape[0])

    @property
    def length(self) -> int:
        """Frames per window, L."""
        return int(self.global_poses.shape[1])

    def head_and_hands_features(self) -> Tensor:
        """The headset observation: head, left wrist, right wrist as 12 numbers each. -> shape=[B, L, 3, 12]"""
        return se3.to_features(self.global_poses[..., list(HEAD_AND_HANDS), :, :])

    def body_features(self) -> Tensor:
        """All 22 joints as 12 numbers ``[t, R row-major]`` (264 per frame). -> shape=[B, L, 22, 12]"""
        return se3.to_features(self.global_poses)

    def world_poses(self) -> Tensor:
        """Global poses back in the world frame, ``C^-1 @ global_poses``. -> shape=[B, L, 22, 4, 4]"""
        if self.canonical is None:
            raise MotionDataError("WindowBatch.world_poses: this batch carries no canonical transforms")
        return se3.inverse(self.canonical)[:, None, None] @ self.global_poses

    def to(self, device: torch.device | str) -> WindowBatch:
        """A copy on ``device``."""
        return WindowBatch(
            global_poses=self.global_poses.to(device),
            local_rotations=self.local_rotations.to(device),
            factors={k: v.to(device) for k, v in self.factors.items()},
            canonical=None if self.canonical is None else self.canonical.to(device),
            window_index=None if self.window_index is None else self.window_index.to(device),
        )


def _factor_tensor(values: np.ndarray) -> Tensor:
    values = np.asarray(values)
    if values.dtype.kind in "biu":
        return torch.as_tensor(values.astype(np.int64))
    return torch.as_tensor(values.astype(np.float32))


class MotionWindows:
    """Windows of ``length`` frames, stride ``stride``, over a set of sequences, in a canonical ``frame``.

    Storage (N frames over S sequences, W windows):

    * ``global_poses`` shape=[N, 22, 4, 4] float32, world frame; ``local_rotations`` shape=[N, 22, 3, 3];
      ``factors`` dict of shape=[N] tensors;
    * ``sequence_names``, ``sequence_datasets`` (S), ``sequence_offsets`` shape=[S + 1] int64 (frames of
      sequence s are ``offsets[s]:offsets[s+1]``);
    * ``window_sequence``, ``window_start`` shape=[W] int64 (start frame within the sequence),
      ``canonical`` shape=[W, 4, 4].

    Build it with :meth:`from_sequences`; read it with :meth:`batch` and :meth:`iterate`.
    """

    def __init__(
        self,
        *,
        global_poses: Tensor,
        local_rotations: Tensor,
        factors: dict[str, Tensor],
        sequence_names: Sequence[str],
        sequence_datasets: Sequence[str],
        sequence_offsets: Tensor,
        window_sequence: Tensor,
        window_start: Tensor,
        canonical: Tensor,
        length: int,
        stride: int,
        frame: str,
        keep_height: bool = True,
        fps: float = 30.0,
    ):
        self.frame = check_frame(frame)
        self.length, self.stride, self.keep_height, self.fps = (
            int(length),
            int(stride),
            bool(keep_height),
            fps,
        )
        N = global_poses.shape[0]
        S, W = len(sequence_names), int(window_sequence.shape[0])
        if tuple(global_poses.shape[1:]) != (NUM_JOINTS, 4, 4) or tuple(local_rotations.shape) != (
            N,
            NUM_JOINTS,
            3,
            3,
        ):
            raise MotionDataError(
                f"MotionWindows: frames must be [N, 22, 4, 4] and [N, 22, 3, 3], got "
                f"{tuple(global_poses.shape)} and {tuple(local_rotations.shape)}"
            )
        if len(sequence_datasets) != S or tuple(sequence_offsets.shape) != (S + 1,):
            raise MotionDataError("MotionWindows: sequence names, datasets and offsets disagree in length")
        if int(sequence_offsets[-1]) != N:
            raise MotionDataError(
                f"MotionWindows: offsets end at {int(sequence_offsets[-1])}, frames are {N}"
            )
        if tuple(window_start.shape) != (W,) or tuple(canonical.shape) != (W, 4, 4):
            raise MotionDataError(
                "MotionWindows: window_sequence, window_start and canonical disagree in length"
            )
        for key, value in factors.items():
            if tuple(value.shape) != (N,):
                raise MotionDataError(
                    f"MotionWindows: factor {key!r} has shape {tuple(value.shape)}, expected ({N},)"
                )
        self.global_poses = global_poses
        self.local_rotations = local_rotations
        self.factors = dict(factors)
        self.sequence_names = list(sequence_names)
        self.sequence_datasets = list(sequence_datasets)
        self.sequence_offsets = sequence_offsets.long()
        self.window_sequence = window_sequence.long()
        self.window_start = window_start.long()
        self.canonical = canonical
        self._first_frame = self.sequence_offsets[self.window_sequence] + self.window_start
        if W and int((self._first_frame + self.length).max()) > N:
            raise MotionDataError("MotionWindows: a window runs past the frames of its sequence")
        self._steps = torch.arange(self.length, device=global_poses.device)

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_sequences(
        cls,
        sequences: Sequence[MotionSequence],
        length: int,
        stride: int = STRIDE,
        frame: str = "pelvis",
        keep_height: bool = True,
        datasets: Sequence[str] | None = None,
        fps: float | None = None,
    ) -> MotionWindows:
        """Window already-resampled sequences.

        ``fps`` labels the windows; by default the median rate, and then the rates must agree within 1%
        (``RATE_TOLERANCE``; e.g. BVH frame times of 0.0333 s give 30.00003 Hz).

        Sequences shorter than ``length`` contribute frames but no windows. Only the factors present in
        every sequence are kept. ``datasets`` (one per sequence) defaults to ``provenance.dataset``.
        """
        check_frame(frame)
        rates = sorted(float(s.fps) for s in sequences)
        if fps is None and rates and rates[-1] > rates[0] * (1 + RATE_TOLERANCE):
            raise MotionDataError(
                f"MotionWindows.from_sequences: frame rates differ ({rates[0]:g} to {rates[-1]:g} Hz); pass fps"
            )
        if fps is None:
            fps = float(np.median(rates)) if rates else 30.0
        datasets = list(datasets) if datasets is not None else [s.provenance.dataset for s in sequences]
        keys = set.intersection(*(set(s.factors) for s in sequences)) if sequences else set()
        poses, locals_, offsets, win_seq, win_start = [], [], [0], [], []
        factors: dict[str, list[Tensor]] = {k: [] for k in sorted(keys)}
        for i, s in enumerate(sequences):
            with torch.no_grad():
                poses.append(s.global_poses().float())
            locals_.append(s.local_rotations.float())
            offsets.append(offsets[-1] + s.num_frames)
            for k in factors:
                factors[k].append(_factor_tensor(s.factors[k]))
            starts = window_starts(s.num_frames, length, stride)
            win_seq.append(np.full(len(starts), i, dtype=np.int64))
            win_start.append(starts)
        global_poses = torch.cat(poses) if poses else torch.zeros(0, NUM_JOINTS, 4, 4)
        local_rotations = torch.cat(locals_) if locals_ else torch.zeros(0, NUM_JOINTS, 3, 3)
        sequence_offsets = torch.tensor(offsets, dtype=torch.int64)
        window_sequence = torch.as_tensor(np.concatenate(win_seq) if win_seq else np.zeros(0, np.int64))
        window_start = torch.as_tensor(np.concatenate(win_start) if win_start else np.zeros(0, np.int64))
        last = sequence_offsets[window_sequence] + window_start + (length - 1)
        canonical = canonical_transforms(global_poses[last], frame, keep_height)
        return cls(
            global_poses=global_poses,
            local_rotations=local_rotations,
            factors={k: torch.cat(v) for k, v in factors.items()},
            sequence_names=[s.name for s in sequences],
            sequence_datasets=datasets,
            sequence_offsets=sequence_offsets,
            window_sequence=window_sequence,
            window_start=window_start,
            canonical=canonical,
            length=length,
            stride=stride,
            frame=frame,
            keep_height=keep_height,
            fps=fps,
        )

    # -- reading ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.window_sequence.shape[0])

    def __repr__(self) -> str:
        return (
            f"MotionWindows({len(self)} windows of {self.length} frames, stride {self.stride}, frame={self.frame!r}, "
            f"{self.num_sequences} sequences, {self.num_frames} frames at {self.fps:g} Hz)"
        )

    @property
    def num_sequences(self) -> int:
        return len(self.sequence_names)

    @property
    def num_frames(self) -> int:
        return int(self.global_poses.shape[0])

    @property
    def factor_names(self) -> tuple[str, ...]:
        return tuple(self.factors)

    def _indices(self, indices) -> Tensor:
        idx = torch.as_tensor(indices, dtype=torch.int64, device=self.window_sequence.device).reshape(-1)
        if idx.numel() and (int(idx.min()) < -len(self) or int(idx.max()) >= len(self)):
            raise IndexError(f"MotionWindows.batch: window index out of range for {len(self)} windows")
        return idx % max(len(self), 1)

    def batch(self, indices) -> WindowBatch:
        """The windows ``indices`` (LongTensor, list or array of shape [B]) in their canonical frames."""
        idx = self._indices(indices)
        frames = self._first_frame[idx, None] + self._steps  # [B, L]
        C = self.canonical[idx]
        gathered = self.global_poses[frames].flatten(1, 2)  # [B, L * 22, 4, 4]
        # one bmm of B (4 x 4) @ (4 x 4 L 22) products; ~4x faster than broadcasting C over L x 22 tiny matmuls
        poses = torch.einsum("bij,bnjk->bnik", C, gathered).unflatten(1, (self.length, NUM_JOINTS))
        local = self.local_rotations[frames].clone()
        local[..., 0, :, :] = poses[..., 0, :3, :3]
        return WindowBatch(
            global_poses=poses,
            local_rotations=local,
            factors={k: v[frames] for k, v in self.factors.items()},
            canonical=C,
            window_index=idx,
        )

    def iterate(
        self,
        batch_size: int,
        shuffle: bool = False,
        generator: torch.Generator | None = None,
        drop_last: bool = False,
    ) -> Iterator[WindowBatch]:
        """Batches over all windows (one epoch); ``shuffle`` draws a permutation from ``generator``."""
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise ConfigError(f"batch_size: must be a positive integer, got {batch_size!r}")
        n = len(self)
        order = torch.randperm(n, generator=generator) if shuffle else torch.arange(n)
        stop = n - n % batch_size if drop_last else n
        for begin in range(0, stop, batch_size):
            yield self.batch(order[begin : begin + batch_size])

    def num_batches(self, batch_size: int, drop_last: bool = False) -> int:
        return len(self) // batch_size if drop_last else -(-len(self) // batch_size)

    def window_info(self, index: int) -> dict:
        """Where window ``index`` comes from: sequence name, dataset, first frame in the sequence."""
        s = int(self.window_sequence[index])
        return {
            "sequence": self.sequence_names[s],
            "dataset": self.sequence_datasets[s],
            "start": int(self.window_start[index]),
            "length": self.length,
        }

    def sequence_poses(self, sequence: int | str) -> Tensor:
        """World-frame global poses of one whole sequence (index or name). -> shape=[T, 22, 4, 4]"""
        s = self.sequence_names.index(sequence) if isinstance(sequence, str) else int(sequence)
        return self.global_poses[self.sequence_offsets[s] : self.sequence_offsets[s + 1]]

    # -- derived views ------------------------------------------------------------------------------
    def subset(self, indices) -> MotionWindows:
        """The windows ``indices`` only (frames shared, not copied)."""
        idx = self._indices(indices)
        return self._replace(self.window_sequence[idx], self.window_start[idx], self.canonical[idx])

    def _replace(self, window_sequence, window_start, canonical, **tensors) -> MotionWindows:
        return MotionWindows(
            global_poses=tensors.get("global_poses", self.global_poses),
            local_rotations=tensors.get("local_rotations", self.local_rotations),
            factors=tensors.get("factors", self.factors),
            sequence_names=self.sequence_names,
            sequence_datasets=self.sequence_datasets,
            sequence_offsets=tensors.get("sequence_offsets", self.sequence_offsets),
            window_sequence=window_sequence,
            window_start=window_start,
            canonical=canonical,
            length=self.length,
            stride=self.stride,
            frame=self.frame,
            keep_height=self.keep_height,
            fps=self.fps,
        )

    def to(self, device: torch.device | str) -> MotionWindows:
        """A copy with all tensors on ``device`` (batches are then gathered there)."""
        return self._replace(
            self.window_sequence.to(device),
            self.window_start.to(device),
            self.canonical.to(device),
            global_poses=self.global_poses.to(device),
            local_rotations=self.local_rotations.to(device),
            factors={k: v.to(device) for k, v in self.factors.items()},
            sequence_offsets=self.sequence_offsets.to(device),
        )

    # -- serialisation (hmdlib.data.cache) ----------------------------------------------------------
    def state_dict(self) -> dict:
        """Plain tensors and lists for ``torch.save`` (``weights_only`` loadable); the constant last row of the
        4x4 poses is dropped."""
        return {
            "global_poses_3x4": self.global_poses[..., :3, :].contiguous().cpu(),
            "local_rotations": self.local_rotations.cpu(),
            "factors": {k: v.cpu() for k, v in self.factors.items()},
            "sequence_names": list(self.sequence_names),
            "sequence_datasets": list(self.sequence_datasets),
            "sequence_offsets": self.sequence_offsets.cpu(),
            "window_sequence": self.window_sequence.cpu(),
            "window_start": self.window_start.cpu(),
            "canonical": self.canonical.cpu(),
            "length": self.length,
            "stride": self.stride,
            "frame": self.frame,
            "keep_height": self.keep_height,
            "fps": float(self.fps),
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> MotionWindows:
        top = state["global_poses_3x4"]
        bottom = torch.zeros(*top.shape[:-2], 1, 4, dtype=top.dtype)
        bottom[..., 0, 3] = 1.0
        fields = {k: v for k, v in state.items() if k != "global_poses_3x4"}
        return cls(global_poses=torch.cat([top, bottom], -2), **fields)
