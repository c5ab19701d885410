"""Import whole folders of motion files, skipping (and reporting) the ones that cannot be read.

* BVH (``*.bvh``): :func:`hmdlib.data.bvh.load_bvh`, e.g. the Bandai Namco datasets or CMU (cgspeed).
* AMASS (``*.npz``) in its own layout ``root/DATASET/SUBJECT/*.npz``: :func:`load_amass_npz` with the
  dataset tag ``"amass/<DATASET>"``. The paper trained on the AMASS subsets KIT, MPI_HDM05 and CMU
  (:data:`PAPER_AMASS_DATASETS`); select them with ``datasets=``. AMASS's per-subject ``shape.npz``
  (betas only) is skipped as "no motion".

Every file is checked as its importer documents (docs/data.md, "What each importer accepts"); frame rates
by :func:`hmdlib.data.motion.check_source_fps` (20-2000 Hz), the one rule for every source. Lengths are
not checked here (sequences come back at their source rate): :func:`hmdlib.data.datasets.prepare_sequences`
drops clips shorter than L_test and names each one.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import torch

from hmdlib.data.amass import load_amass_npz
from hmdlib.data.bvh import load_bvh
from hmdlib.data.motion import MotionSequence, check_source_fps
from hmdlib.errors import MotionDataError
from hmdlib.skeleton import Skeleton

__all__ = ["PAPER_AMASS_DATASETS", "ImportReport", "import_directory", "import_amass"]

PAPER_AMASS_DATASETS: tuple[str, ...] = ("KIT", "MPI_HDM05", "CMU")
"""The AMASS subsets Dittadi et al. (2021) used."""


@dataclass
class ImportReport:
    """What a directory import produced: the sequences and every file it skipped, with the reason."""

    sequences: list[MotionSequence] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return sum(s.num_frames for s in self.sequences)

    def summary(self) -> str:
        """One line per skipped file after a count, e.g. for logs or a notebook cell."""
        lines = [
            f"imported {len(self.sequences)} sequences ({self.num_frames} frames), skipped {len(self.skipped)}"
        ]
        lines += [f"  skipped {path}: {reason}" for path, reason in self.skipped]
        return "\n".join(lines)


def _load(
    path: Path, root: Path, layout: str, skeleton_map: str, skeleton: Skeleton | None, torso: str = "natural"
) -> MotionSequence:
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        sequence = load_bvh(path, skeleton_map=skeleton_map, skeleton=skeleton, torso=torso)
        check_source_fps(sequence.fps, str(path))  # the one rule for frame rates (AMASS applies it itself)
        return sequence
    if suffix == ".npz":
        if path.name == "shape.npz":
            raise MotionDataError(f"{path}: no motion (AMASS body-shape file)")
        tag = "amass"
        if layout == "amass":
            tag = f"amass/{path.relative_to(root).parts[0]}"
        rel = path.relative_to(root).with_suffix("")
        return load_amass_npz(path, dataset=tag, skeleton=skeleton, name="/".join(rel.parts))
    raise MotionDataError(f"{path}: unsupported file type {suffix!r} (expected .bvh or .npz)")


def import_directory(
    root: str | Path,
    pattern: str = "**/*",
    layout: str = "auto",
    datasets: Sequence[str] | None = None,
    skeleton_map: str = "auto",
    skeleton: Skeleton | None = None,
    strict: bool = False,
    progress: bool = False,
    workers: int = 1,
    torso: str = "natural",
) -> ImportReport:
    """Import every ``.bvh`` / ``.npz`` under ``root`` matching the glob ``pattern``, in sorted order.

    layout: ``"amass"`` (``root/DATASET/SUBJECT/*.npz``, dataset tag ``"amass/<DATASET>"``), ``"flat"``
    (tag from the loader), or ``"auto"`` (``"amass"`` when ``root`` holds ``.npz`` files two folders deep).
    datasets: with the AMASS layout, import only these subfolders of ``root`` (e.g. :data:`PAPER_AMASS_DATASETS`);
        absent ones are reported in ``skipped``, and it is an error when none is present.
    strict: raise the first :class:`MotionDataError` instead of recording it in ``ImportReport.skipped``.
    progress: show a tqdm bar.
    workers: processes to load files in (1: in this process). Each worker uses one torch thread;
        the result (order, skips) is the same for any number. 2 workers import the 524 Bandai clips in
        about 8 s (docs/real_data.md).
    torso: BVH retargeting mode, see :func:`hmdlib.data.retarget.aligned_joints`.
    """
    root = Path(root)
    if not root.is_dir():
        raise MotionDataError(f"{root}: not a directory")
    files = sorted(p for p in root.glob(pattern) if p.is_file() and p.suffix.lower() in (".bvh", ".npz"))
    if layout == "auto":
        deep = any(p.suffix.lower() == ".npz" and len(p.relative_to(root).parts) == 3 for p in files)
        layout = "amass" if deep else "flat"
    if layout not in ("amass", "flat"):
        raise MotionDataError(f"{root}: unknown layout {layout!r}; use 'auto', 'amass' or 'flat'")
    if datasets is not None:
        if layout != "amass":
            raise MotionDataError(f"{root}: 'datasets' selects AMASS subfolders and needs layout='amass'")
        present = {p.relative_to(root).parts[0] for p in files if len(p.relative_to(root).parts) > 1}
        if not present & set(datasets):
            raise MotionDataError(
                f"{root}: none of the datasets {list(datasets)} found (present: {sorted(present)})"
            )
        files = [p for p in files if p.relative_to(root).parts[0] in set(datasets)]
    report = ImportReport()
    for name in sorted(set(datasets or ()) - {p.relative_to(root).parts[0] for p in files}):
        report.skipped.append((str(root / name), "requested dataset not found"))
    if workers < 1:
        raise MotionDataError(f"{root}: workers must be >= 1, got {workers}")
    args = [(path, root, layout, skeleton_map, skeleton, torso) for path in files]
    pool = None
    if workers > 1 and len(files) > 1:
        import multiprocessing

        # fork where there is one (as torch's DataLoader does): spawned workers re-import torch (seconds)
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        pool = ProcessPoolExecutor(
            min(workers, len(files)), mp_context=multiprocessing.get_context(method), initializer=_init_worker
        )
        packed = pool.map(_try_load_packed, args, chunksize=max(1, len(files) // (8 * workers)))
        results = ((None if r is None else _unpack(r, skeleton), e) for r, e in packed)
    else:
        results = map(_try_load, args)
    if progress:
        from tqdm.auto import tqdm

        results = tqdm(results, total=len(files), desc=f"importing {root.name}", unit="file")
    try:
        for path, (seq, error) in zip(files, results, strict=True):
            if error is None:
                report.sequences.append(seq)
                continue
            if strict:
                raise error
            message = str(error)
            prefix = f"{path}: "
            report.skipped.append(
                (str(path), message[len(prefix) :] if message.startswith(prefix) else message)
            )
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return report


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _try_load(args) -> tuple[MotionSequence | None, MotionDataError | None]:
    try:
        return _load(*args), None
    except MotionDataError as exc:
        return None, exc


def _try_load_packed(args) -> tuple[tuple | None, MotionDataError | None]:
    """:func:`_try_load` for a worker process: numpy arrays pickle far faster than tensors (shared memory)."""
    seq, error = _try_load(args)
    if seq is None:
        return None, error
    packed = (seq.name, seq.local_rotations.numpy(), seq.root_position.numpy(), seq.fps, seq.provenance)
    return (packed, seq.factors), None


def _unpack(item, skeleton: Skeleton | None) -> MotionSequence:
    (name, local, root, fps, provenance), factors = item
    return MotionSequence(
        name=name,
        local_rotations=torch.from_numpy(local),
        root_position=torch.from_numpy(root),
        fps=fps,
        provenance=provenance,
        skeleton=skeleton or Skeleton.smpl_mean(),
        factors=factors,
    )


def import_amass(
    root: str | Path, datasets: Sequence[str] | None = PAPER_AMASS_DATASETS, **kwargs
) -> ImportReport:
    """AMASS in its own layout, by default the paper's subsets KIT, MPI_HDM05 and CMU (``datasets=None``: all)."""
    return import_directory(root, pattern="*/*/*.npz", layout="amass", datasets=datasets, **kwargs)
