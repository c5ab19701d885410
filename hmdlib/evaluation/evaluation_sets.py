"""The windows a method is scored on, and where they come from: a whole dataset, or a held-out split.

* :func:`import_test_windows` (files or folders, one call): **every** ``L_test = 64``-frame window (stride 4)
  of every clip, no split, for data a method was not trained on. Each file is imported by
  :func:`hmdlib.data.load_source` (resampled to exactly 30 Hz, the preprocessing's rules) and windowed by
  :meth:`hmdlib.data.MotionWindows.from_sequences`, as the test split is; every file it drops is named with
  the reason (a clip shorter than L_test, or one the importer rejects).
* :func:`held_out_test_windows` (a :class:`~hmdlib.data.PreparedData`): its test split (5 % of each dataset's
  sequences), counted against all the dataset's L_test windows (``n of N``), so that a report says it is a
  subset. An empty split is an error naming the data and why, never an empty result.
* :func:`select_windows`: a subset of the windows (every ``k``-th, or at most ``n`` evenly spaced), e.g. for
  drawing many poses per frame: the memory of ``S`` samples grows with ``S x windows``.

An :class:`EvaluationSet` carries the windows with what a report needs: its name, whether it is a whole
dataset or a split, how many windows the whole holds, the dropped files, the subset taken.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from hmdlib.data.datasets import PreparedData, discover_sources, load_source
from hmdlib.data.preprocess import STRIDE, TEST_LENGTH, num_windows
from hmdlib.data.windows import MotionWindows
from hmdlib.errors import ConfigError, HmdError, MotionDataError

Tensor = torch.Tensor

__all__ = ["EvaluationSet", "import_test_windows", "held_out_test_windows", "select_windows"]


@dataclass
class EvaluationSet:
    """Test windows and their origin.

    name: the source as given (a folder, ``"bandai"``, ``"synthetic"``, ...).
    windows: :class:`~hmdlib.data.MotionWindows` of ``L_test`` frames (possibly a subset, see ``selection``).
    kind: ``"whole"`` (every window of the source) or ``"split"`` (the source's held-out test split).
    total_windows: the L_test windows of all the source's kept clips (for ``"whole"`` the full set's size).
    available_windows: the windows of the set before :meth:`subset` (``len(windows)`` when none was taken).
    selection: how the subset was taken (``"every 16th window"``), ``None`` for all windows.
    dropped: ``{"path", "reason"}`` of every file or clip left out (too short, or rejected by its importer).
    sources: the motion files read (``"whole"``) or the dataset's sources (``"split"``).
    manifest_hash: of the prepared data (``"split"``); ``None`` for a whole-dataset import.
    """

    name: str
    windows: MotionWindows
    kind: str
    total_windows: int
    available_windows: int
    selection: str | None = None
    dropped: list[dict] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    manifest_hash: str | None = None

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def frame(self) -> str:
        return self.windows.frame

    def subset(self, indices, selection: str) -> EvaluationSet:
        """The windows ``indices`` (into the current windows) only; ``selection`` says how they were chosen."""
        return replace(self, windows=self.windows.subset(indices), selection=selection)

    def describe(self) -> str:
        """One line for a report, e.g. ``"cmu: every window, 134 windows from 12 clips (2 files dropped)"`` or
        ``"bandai: test split, 17 of 134 windows (5 % of the sequences held out)"``."""
        w = self.windows
        if self.kind == "whole":
            text = f"{self.name}: every window, {self.available_windows} windows from {w.num_sequences} clips"
        else:
            text = f"{self.name}: test split, {self.available_windows} of {self.total_windows} windows"
        if self.dropped:
            text += f" ({len(self.dropped)} {'file' if len(self.dropped) == 1 else 'files'} dropped)"
        if self.selection is not None:
            text += f"; scored on {len(w)} of them ({self.selection})"
        return text

    def to_dict(self) -> dict:
        """JSON-able summary (no tensors)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "frame": self.frame,
            "windows": len(self.windows),
            "available_windows": self.available_windows,
            "total_windows": self.total_windows,
            "selection": self.selection,
            "clips": self.windows.num_sequences,
            "window_length": self.windows.length,
            "fps": float(self.windows.fps),
            "dropped": list(self.dropped),
            "sources": list(self.sources),
            "manifest_hash": self.manifest_hash,
        }


def _reason(exc: Exception, path: Path) -> str:
    message = str(exc)
    prefix = f"{path}: "
    return message[len(prefix) :] if message.startswith(prefix) else message


def import_test_windows(
    paths: Sequence[str | Path] | str | Path,
    *,
    name: str | None = None,
    frame: str = "pelvis",
    dataset: str | None = None,
    keep_height: bool = True,
    length: int = TEST_LENGTH,
    stride: int = STRIDE,
    progress: bool = False,
) -> EvaluationSet:
    """Every ``length``-frame window (stride ``stride``) of the motion files or folders ``paths``, no split.

    paths: BVH / AMASS ``.npz`` files or folders (searched recursively), or ``"bandai"``, ``"cmu"``,
        ``"amass"`` for those folders of the shared data (:func:`hmdlib.data.discover_sources`).
    name: the set's name in reports (default: the paths joined by ``+``).
    frame: the windows' canonical frame (``"pelvis"`` or ``"headset"``), as in the test split.
    dataset: tag for every file (picks the BVH skeleton map), as in :func:`hmdlib.data.load_source`.
    Returns an :class:`EvaluationSet` of kind ``"whole"`` whose ``dropped`` names every file left out with
    its reason (shorter than ``length`` frames at 30 Hz, or rejected by its importer).
    Raises :class:`ConfigError` for a missing path or one without motion files, :class:`MotionDataError`
    naming every file when none gives a window.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    label = name or "+".join(str(p) for p in paths)
    files = discover_sources(paths)
    iterator = files
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(files, desc=f"importing {label}", unit="file")
    kept, dropped = [], []
    for path in iterator:
        try:
            kept.append(load_source(path, dataset, min_frames=length))
        except HmdError as exc:  # ShortClipError (too short) or anything the importer rejects
            dropped.append({"path": str(path), "reason": _reason(exc, path)})
    if not kept:
        raise MotionDataError(
            f"test windows {label}: none of the {len(files)} files gives a {length}-frame window: "
            + "; ".join(f"{d['path']}: {d['reason']}" for d in dropped)
        )
    windows = MotionWindows.from_sequences(
        kept, length=length, stride=stride, frame=frame, keep_height=keep_height
    )
    return EvaluationSet(
        name=label,
        windows=windows,
        kind="whole",
        total_windows=len(windows),
        available_windows=len(windows),
        dropped=dropped,
        sources=[str(f) for f in files],
    )


def held_out_test_windows(data: PreparedData, name: str | None = None) -> EvaluationSet:
    """The test split of prepared data, with the number of L_test windows in the whole dataset.

    Raises :class:`MotionDataError` naming the data when the split is empty (a dataset of fewer than 3
    kept sequences holds none out: :func:`hmdlib.data.preprocess.split_counts`), with the counts and the
    remedy (score every window with :func:`import_test_windows`, ``hmd evaluate --test-data``).
    """
    manifest = data.manifest
    label = name or "+".join(manifest.get("sources", [])) or "data"
    test = data.test
    records = manifest.get("sequences", [])
    total = sum(num_windows(int(r["frames"]), test.length, test.stride) for r in records)
    dropped = [  # the manifest's record of dropped clips and skipped files (hmdlib.data.datasets)
        {"path": d.get("source", d.get("path", d.get("name"))), "reason": d.get("reason", "")}
        for d in manifest.get("dropped", []) + manifest.get("skipped", [])
    ]
    if len(test) == 0:
        counts = manifest.get("counts", {})
        per = [
            f"{d}: {c['sequences']['train']} train, {c['sequences']['validation']} validation, "
            f"{c['sequences']['test']} test"
            for d, c in counts.items()
            if d != "total"
        ]
        raise MotionDataError(
            f"{label}: the test split is empty ({len(records)} kept sequences, "
            f"{len(dropped)} files dropped; {'; '.join(per) or 'no counts'}): a dataset of fewer than 3 "
            "sequences goes entirely to training, and a held-out sequence shorter than "
            f"{test.length} frames gives no window. Score every window of it instead "
            "(hmd evaluate --test-data, hmdlib.evaluation.import_test_windows)"
        )
    return EvaluationSet(
        name=label,
        windows=test,
        kind="split",
        total_windows=total,
        available_windows=len(test),
        dropped=dropped,
        sources=[str(s) for s in manifest.get("sources", [])],
        manifest_hash=data.manifest_hash,
    )


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def select_windows(
    num: int, windows: int | Sequence[int] | Tensor | None = None, max_windows: int | None = None
) -> tuple[Tensor, str | None]:
    """Which of ``num`` windows to score, and how to say it.

    windows: ``None`` (all), an int ``k`` (every ``k``-th window, from the first), or an index
        (sequence or LongTensor of window numbers, each in ``[0, num)``).
    max_windows: at most this many, evenly spaced over the (selected) windows (``None``: no limit).
    -> (indices shape=[n] int64, sorted; a description such as ``"every 16th window"`` or ``None`` when all
    windows are kept). Raises ConfigError for a stride or limit below 1 or an index out of range.
    """
    notes = []
    if windows is None:
        idx = torch.arange(num)
    elif isinstance(windows, int) and not isinstance(windows, bool):
        if windows < 1:
            raise ConfigError(f"windows: a stride must be a positive integer, got {windows}")
        idx = torch.arange(0, num, windows)
        if windows > 1:
            notes.append(f"every {_ordinal(windows)} window")
    else:
        idx = torch.as_tensor(windows, dtype=torch.int64).reshape(-1)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= num):
            raise ConfigError(
                f"windows: indices must be in [0, {num}), got {int(idx.min())}..{int(idx.max())}"
            )
        idx = torch.unique(idx)
        notes.append(f"{len(idx)} chosen windows")
    if max_windows is not None:
        if not (isinstance(max_windows, int) and max_windows >= 1):
            raise ConfigError(f"max_windows: must be a positive integer, got {max_windows!r}")
        if len(idx) > max_windows:
            pick = torch.linspace(0, len(idx) - 1, max_windows, dtype=torch.float64).round().long()
            idx = idx[torch.unique(pick)]
            notes.append(f"{len(idx)} evenly spaced windows")
    if len(idx) == num:
        return idx, None
    return idx, ", then ".join(notes)
