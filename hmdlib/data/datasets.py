"""Prepared datasets: train / validation / test :class:`~hmdlib.data.windows.MotionWindows`, cached on disk.

* :func:`prepare_sequences` applies the paper's preprocessing (:mod:`hmdlib.data.preprocess`) to sequences
  in memory.
* :func:`prepare_synthetic` does it for the embedded synthetic world (:mod:`hmdlib.data.synthetic`),
  :func:`prepare_real` for AMASS ``.npz`` and BVH files or folders; both go through the cache
  (:mod:`hmdlib.data.cache`): reused when nothing changed, rebuilt when anything did or the entry is corrupt.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

import hmdlib
from hmdlib.data import cache
from hmdlib.data.augment import MIX_DATASET, check_levers, copy_levers, mixed_in
from hmdlib.data.augment import augment as augment_sequences
from hmdlib.data.motion import SOURCE_FPS_RANGE, MotionSequence, Provenance, check_source_fps
from hmdlib.data.preprocess import (
    PREPROCESS_VERSION,
    SPLITS,
    STRIDE,
    TARGET_FPS,
    TEST_FRACTION,
    TEST_LENGTH,
    TRAIN_LENGTH,
    VALIDATION_FRACTION,
    check_frame,
    split_sequences,
)
from hmdlib.data.resample import decimation_factor, resample
from hmdlib.data.windows import RATE_TOLERANCE, MotionWindows
from hmdlib.errors import ConfigError, HmdError, MotionDataError, ShortClipError

__all__ = [
    "PreparedData",
    "prepare_sequences",
    "prepare_synthetic",
    "prepare_real",
    "prepare_cached",
    "discover_sources",
    "load_source",
    "REAL_DATASETS",
    "SOURCE_SUFFIXES",
    "SOURCE_FPS_RANGE",
    "check_source_fps",
    "resample",
    "short_clip_problem",
]

logger = logging.getLogger(__name__)

REAL_DATASETS = ("bandai", "cmu", "amass")
SOURCE_SUFFIXES = (".bvh", ".npz")
# Modules whose source defines the prepared numbers; their hashes are part of every cache key.
_CORE_MODULES = (
    "hmdlib.data.preprocess",
    "hmdlib.data.resample",
    "hmdlib.data.windows",
    "hmdlib.data.motion",
    "hmdlib.skeleton.smpl22",
    "hmdlib.skeleton.kinematics",
    "hmdlib.geometry.se3",
)
# datasets itself: prepare_sequences and the manifest it writes (and, for real data, the clip rules) decide
# the numbers of both kinds
_SYNTHETIC_MODULES = ("hmdlib.data.synthetic", "hmdlib.data.datasets")
_REAL_MODULES = (
    "hmdlib.data.bvh_parser",
    "hmdlib.data.bvh",
    "hmdlib.data.amass",
    "hmdlib.data.retarget",
    "hmdlib.data.sources",
    "hmdlib.data.datasets",
)
_VOLATILE = ("created", "log", "data_file", "cache_path")


@dataclass
class PreparedData:
    """The three splits of a prepared dataset and its manifest.

    train, validation: windows of ``L = 16`` frames; test: ``L_test = 64``; all stride 4, one canonical frame.
    manifest: JSON-able dict (sources, parameters, counts, per-sequence split, dropped and skipped files, log).
    manifest_hash: SHA-256 of the manifest without its volatile fields (creation time, log, cache file
    details): equal for equal inputs, whether built or loaded; store it with a checkpoint.
    """

    train: MotionWindows
    validation: MotionWindows
    test: MotionWindows
    manifest: dict
    manifest_hash: str
    cache_path: Path | None = None
    from_cache: bool = False

    def split(self, name: str) -> MotionWindows:
        if name not in SPLITS:
            raise ConfigError(f"split: unknown split {name!r}; choose one of {', '.join(SPLITS)}")
        return getattr(self, name)

    @property
    def frame(self) -> str:
        return self.train.frame

    def __repr__(self) -> str:
        return (
            f"PreparedData(frame={self.frame!r}, train={len(self.train)}, validation={len(self.validation)}, "
            f"test={len(self.test)} windows, hash={self.manifest_hash[:12]}, from_cache={self.from_cache})"
        )


def _manifest_hash(manifest: dict) -> str:
    stable = {k: v for k, v in manifest.items() if k not in _VOLATILE}
    return hashlib.sha256(json.dumps(stable, sort_keys=True, default=str).encode()).hexdigest()


def _content_digest(sequences: Sequence[MotionSequence]) -> str:
    h = hashlib.sha256()
    for s in sequences:
        h.update(s.name.encode())
        h.update(s.local_rotations.float().contiguous().numpy().tobytes())
        h.update(s.root_position.float().contiguous().numpy().tobytes())
    return h.hexdigest()


# -- what a usable clip is: the one place that decides (importers, load_source, prepare_sequences) ------------
def short_clip_problem(sequence: MotionSequence, min_frames: int = TEST_LENGTH) -> str | None:
    """The rule for a clip's length: at least ``min_frames`` (L_test = 64) frames at its (resampled) rate.

    -> ``None`` when long enough, else the reason, e.g. ``"40 frames at 30 Hz (160 at 120 Hz in the source),
    shorter than L_test = 64 frames"``; the caller names the file."""
    if sequence.num_frames >= min_frames:
        return None
    source_fps = float(sequence.provenance.source_fps)
    source_frames = round(sequence.num_frames * source_fps / float(sequence.fps))
    origin = "" if source_fps == sequence.fps else f" (~{source_frames} at {source_fps:g} Hz in the source)"
    return (
        f"{sequence.num_frames} frames at {float(sequence.fps):g} Hz{origin}, shorter than L_test = {min_frames} "
        "frames (the shortest clip the preprocessing keeps)"
    )


def _sequence_ids(sequences: Sequence[MotionSequence], datasets: Sequence[str]) -> list[str]:
    """Names, made unique within a dataset by appending the source where they clash."""
    seen: dict[tuple[str, str], int] = {}
    for s, d in zip(sequences, datasets, strict=True):
        seen[(d, s.name)] = seen.get((d, s.name), 0) + 1
    return [
        s.name if seen[(d, s.name)] == 1 else f"{s.name}@{s.provenance.source}"
        for s, d in zip(sequences, datasets, strict=True)
    ]


def prepare_sequences(
    sequences: Sequence[MotionSequence],
    *,
    frame: str = "pelvis",
    keep_height: bool = True,
    split_seed: int = 0,
    test_fraction: float = TEST_FRACTION,
    validation_fraction: float = VALIDATION_FRACTION,
    train_length: int = TRAIN_LENGTH,
    test_length: int = TEST_LENGTH,
    stride: int = STRIDE,
    target_fps: float = TARGET_FPS,
    datasets: Sequence[str] | None = None,
    augment: Sequence[str] = (),
) -> PreparedData:
    """The paper's preprocessing (Sec. 5.1) of in-memory sequences, no cache.

    Resample each sequence to exactly ``target_fps`` (:func:`resample`: integer decimation where it
    reaches the rate, interpolation otherwise), drop those shorter than ``test_length`` frames (each named,
    with its length, in ``manifest["dropped"]`` and ``manifest["log"]``), split by sequence within each
    dataset (``datasets``, default ``provenance.dataset``), window (train/validation ``train_length``, test
    ``test_length``, ``stride``) in the canonical ``frame``. ``augment``: levers of
    :mod:`hmdlib.data.augment` (``"mirror"``, ``"speed:1.25"``, ...), each adding one copy of every *training*
    clip to the training windows (never to validation or test; listed in ``manifest["augment"]``);
    ``"synthetic:M"`` adds M minutes of the synthetic world to them instead (dataset tag ``"synthetic"``).
    Raises :class:`MotionDataError` when there are no sequences, a frame rate is outside
    :data:`SOURCE_FPS_RANGE`, or none is long enough (naming every clip and its length),
    :class:`ConfigError` for an unknown ``frame`` or bad lengths.
    """
    check_frame(frame)
    levers = check_levers(augment)
    if not (
        isinstance(train_length, int) and isinstance(test_length, int) and 1 <= train_length <= test_length
    ):
        raise ConfigError(
            f"train_length/test_length: need integers 1 <= train_length <= test_length, got {train_length}, {test_length}"
        )
    sequences = list(sequences)
    if not sequences:
        raise MotionDataError("prepare_sequences: no sequences given (empty source list)")
    datasets = list(datasets) if datasets is not None else [s.provenance.dataset for s in sequences]
    if len(datasets) != len(sequences):
        raise ConfigError(f"datasets: {len(datasets)} tags for {len(sequences)} sequences")

    kept, kept_datasets, records, dropped, log = [], [], [], [], []
    for s, d in zip(sequences, datasets, strict=True):
        r = resample(s, target_fps)
        info = {
            "name": s.name,
            "dataset": d,
            "source": s.provenance.source,
            "source_fps": float(s.provenance.source_fps),
            "downsample": max(1, round(float(s.provenance.source_fps) / float(r.fps))),
            "fps": float(r.fps),
            "frames": r.num_frames,
        }
        if decimation_factor(float(s.provenance.source_fps), target_fps) is None:
            # interpolated (resample, here or in load_source), not decimated; only these records carry the key
            info["downsample"] = None
            info["resampled"] = (
                f"interpolated {float(s.provenance.source_fps):g} -> {float(r.fps):g} Hz (slerp, linear root)"
            )
        problem = short_clip_problem(r, test_length)
        if problem is not None:
            dropped.append({**info, "reason": f"shorter than L_test = {test_length} frames"})
            log.append(f"dropped {s.provenance.source} ({s.name}): {problem}")
        else:
            kept.append(r)
            kept_datasets.append(d)
            records.append(info)
    if not kept:
        raise MotionDataError(
            f"prepare_sequences: none of the {len(sequences)} sequences is long enough after resampling to "
            f"{target_fps:g} Hz: " + "; ".join(entry.removeprefix("dropped ") for entry in log)
        )

    ids = _sequence_ids(kept, kept_datasets)
    splits = split_sequences(
        list(zip(kept_datasets, ids, strict=True)), split_seed, test_fraction, validation_fraction
    )
    rates = sorted({float(r.fps) for r in kept})
    if rates[-1] > rates[0] * (1 + RATE_TOLERANCE):  # resample() makes this impossible; never mislabel
        by_rate = ", ".join(f"{r.provenance.source} ({r.name}): {r.fps:g} Hz" for r in kept)
        raise MotionDataError(
            f"prepare_sequences: frame rates differ after resampling, refusing to mix: {by_rate}"
        )
    fps = float(np.median([r.fps for r in kept]))

    windows, added = {}, 0
    for name in SPLITS:
        members = [i for i, sp in enumerate(splits) if sp == name]
        clips, tags = [kept[i] for i in members], [kept_datasets[i] for i in members]
        if name == "train" and levers:
            copies = augment_sequences(clips, levers)
            extra = [resample(m, target_fps) for m in mixed_in(levers)]
            added = len(copies) + len(extra)
            clips = clips + copies + extra
            tags = tags + tags * len(copy_levers(levers)) + [MIX_DATASET] * len(extra)
        windows[name] = MotionWindows.from_sequences(
            clips,
            length=test_length if name == "test" else train_length,
            stride=stride,
            frame=frame,
            keep_height=keep_height,
            datasets=tags,
            fps=fps,
        )
    for rec, sp in zip(records, splits, strict=True):
        rec["split"] = sp

    counts = _counts(records, dropped, windows)
    manifest = {
        "hmdlib_version": hmdlib.__version__,
        "preprocess_version": PREPROCESS_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "parameters": {
            "frame": frame,
            "keep_height": keep_height,
            "target_fps": target_fps,
            "train_length": train_length,
            "test_length": test_length,
            "stride": stride,
            "split_seed": split_seed,
            "test_fraction": test_fraction,
            "validation_fraction": validation_fraction,
        },
        "content_sha256": _content_digest(kept),
        "counts": counts,
        "sequences": records,
        "dropped": dropped,
        "factors": list(windows["train"].factor_names),
        "log": log,
    }
    if levers:  # only then: the manifests (and hashes) of unaugmented data stay what they were
        manifest["augment"] = {
            "levers": list(levers),
            "train_clips_added": added,
        }
    return PreparedData(**windows, manifest=manifest, manifest_hash=_manifest_hash(manifest))


def _counts(records: list[dict], dropped: list[dict], windows: dict[str, MotionWindows]) -> dict:
    """Per dataset and in total: sequences (in, dropped, per split), frames and windows per split."""
    mixed_in_only = {d for w in windows.values() for d in w.sequence_datasets}  # e.g. "synthetic" (augment)
    names = sorted({r["dataset"] for r in records} | {d["dataset"] for d in dropped} | mixed_in_only)
    per: dict[str, dict] = {}
    for d in names + ["total"]:
        per[d] = {
            "sequences_in": 0,
            "dropped_short": 0,
            "sequences": dict.fromkeys(SPLITS, 0),
            "frames": dict.fromkeys(SPLITS, 0),
            "windows": dict.fromkeys(SPLITS, 0),
        }
    for r in records:
        for d in (r["dataset"], "total"):
            per[d]["sequences_in"] += 1
            per[d]["sequences"][r["split"]] += 1
            per[d]["frames"][r["split"]] += r["frames"]
    for r in dropped:
        for d in (r["dataset"], "total"):
            per[d]["sequences_in"] += 1
            per[d]["dropped_short"] += 1
    for split, w in windows.items():
        ds = np.asarray(w.sequence_datasets, dtype=object)[w.window_sequence.numpy()] if len(w) else []
        for d in ds:
            per[d]["windows"][split] += 1
        per["total"]["windows"][split] += len(w)
    return per


# -- the cache --------------------------------------------------------------------------------------------
def _from_payload(payload: dict, manifest: dict, path: Path) -> PreparedData:
    windows = {name: MotionWindows.from_state_dict(payload[name]) for name in SPLITS}
    return PreparedData(
        **windows, manifest=manifest, manifest_hash=_manifest_hash(manifest), cache_path=path, from_cache=True
    )


def prepare_cached(
    kind: str,
    spec: dict,
    build: Callable[[], PreparedData],
    cache_dir: str | Path | None = None,
    rebuild: bool = False,
    use_cache: bool = True,
) -> PreparedData:
    """Load the cache entry for ``spec`` or ``build()`` and store it (the engine of the ``prepare_*``).

    kind: a folder prefix (``"synthetic"``, ``"real"``); spec: JSON-able description of *everything* the
    data depend on (its SHA-256 is the key). A corrupt entry (truncated, hash mismatch, unreadable) is
    rebuilt and the reason recorded in ``manifest["log"]`` (and logged as a warning), never loaded.
    Concurrent callers (threads or processes) for one entry build it once: the build runs under
    :func:`hmdlib.data.cache.entry_lock`, and a caller that waited for it loads the entry it wrote.
    """
    key = cache.cache_key(spec)
    directory = cache.entry_dir(cache_dir, kind, key)
    if not use_cache:
        data = build()
        manifest = {"key": key, "kind": kind, "spec": spec, **data.manifest}
        return replace(data, manifest=manifest, manifest_hash=_manifest_hash(manifest))
    if not rebuild:
        try:  # the common case, without waiting for a lock
            payload, manifest = cache.load_entry(directory, key)
            return _from_payload(payload, manifest, directory)
        except cache.CacheMiss:
            pass
    with cache.entry_lock(directory):  # one builder per entry; the others wait here, then load its entry
        log = []
        if rebuild:
            log.append("rebuilt on request")
        else:
            try:
                payload, manifest = cache.load_entry(directory, key)
                return _from_payload(payload, manifest, directory)
            except cache.CacheMiss as miss:
                if miss.corrupt:
                    log.append(f"rebuilt: previous cache entry unusable: {miss.reason}")
                    logger.warning("hmdlib cache: %s; rebuilding", miss.reason)
                else:
                    log.append(f"built: {miss.reason}")
        data = build()
        manifest = {"key": key, "kind": kind, "spec": spec, **data.manifest}
        manifest["log"] = log + manifest.get("log", [])
        payload = {name: data.split(name).state_dict() for name in SPLITS}
        manifest = cache.save_entry(directory, payload, manifest)
    return replace(data, manifest=manifest, manifest_hash=_manifest_hash(manifest), cache_path=directory)


def _preprocess_options(frame, keep_height, split_seed) -> dict:
    return {
        "frame": check_frame(frame),
        "keep_height": bool(keep_height),
        "split_seed": int(split_seed),
        "target_fps": TARGET_FPS,
        "train_length": TRAIN_LENGTH,
        "test_length": TEST_LENGTH,
        "stride": STRIDE,
        "test_fraction": TEST_FRACTION,
        "validation_fraction": VALIDATION_FRACTION,
        "preprocess_version": PREPROCESS_VERSION,
    }


def prepare_synthetic(
    minutes: float = 30.0,
    seed: int = 0,
    frame: str = "pelvis",
    cache_dir: str | Path | None = None,
    progress: bool = False,
    *,
    keep_height: bool = True,
    split_seed: int = 0,
    rebuild: bool = False,
    use_cache: bool = True,
) -> PreparedData:
    """The embedded synthetic set (``generate_dataset(minutes, seed)``), preprocessed and cached.

    The cache key holds the generator parameters and the hash of the generator's source code, so editing
    :mod:`hmdlib.data.synthetic` rebuilds. ``rebuild`` forces a rebuild; ``use_cache=False`` neither reads
    nor writes the cache. ``progress`` is accepted for interface symmetry (generation reports none).
    """
    if not (np.isfinite(minutes) and minutes > 0):
        raise ConfigError(f"minutes: must be positive, got {minutes!r}")
    options = _preprocess_options(frame, keep_height, split_seed)
    spec = {
        "generator": {
            "function": "hmdlib.data.synthetic.generate_dataset",
            "minutes": float(minutes),
            "seed": int(seed),
        },
        "preprocess": options,
        "code": cache.code_fingerprint(_CORE_MODULES + _SYNTHETIC_MODULES),
    }

    def build() -> PreparedData:
        try:
            from hmdlib.data.synthetic import generate_dataset
        except ImportError as exc:
            raise HmdError(f"the synthetic generator hmdlib.data.synthetic is not available ({exc})") from exc
        sequences = generate_dataset(minutes=float(minutes), seed=int(seed))
        return prepare_sequences(sequences, frame=frame, keep_height=keep_height, split_seed=split_seed)

    return prepare_cached("synthetic", spec, build, cache_dir, rebuild, use_cache)


def _shared_data_dir() -> Path:
    env = os.environ.get("HMD_SHARED_DATA")
    return Path(env) if env else Path(hmdlib.__file__).resolve().parents[2] / "shared" / "data"


def discover_sources(paths: Sequence[str | Path]) -> list[Path]:
    """Motion files (``.bvh``, ``.npz``) under the given files or folders, recursively, sorted, unique.

    A name among ``bandai``, ``cmu``, ``amass`` that is not an existing path means that folder of the shared
    real data (``$HMD_SHARED_DATA``, default ``../shared/data`` beside the repository).
    Raises :class:`ConfigError` for an empty list, a missing path, or an explicit file of another type.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    if not paths:
        raise ConfigError("paths: empty source list; give BVH/AMASS files or folders")
    found: set[Path] = set()
    for p in paths:
        path = Path(p).expanduser()
        if not path.exists() and str(p) in REAL_DATASETS:
            path = _shared_data_dir() / str(p)
        if not path.exists():
            raise ConfigError(f"paths: {p} does not exist")
        if path.is_file():
            if path.suffix.lower() not in SOURCE_SUFFIXES:
                raise ConfigError(f"paths: {p} is not a motion file (expected {', '.join(SOURCE_SUFFIXES)})")
            found.add(path.resolve())
        else:
            found.update(
                f.resolve() for f in path.rglob("*") if f.is_file() and f.suffix.lower() in SOURCE_SUFFIXES
            )
    if not found:
        raise ConfigError(
            f"paths: no {' or '.join(SOURCE_SUFFIXES)} files under {', '.join(map(str, paths))}"
        )
    return sorted(found)


def load_source(
    path: str | Path,
    dataset: str | None = None,
    target_fps: float | None = TARGET_FPS,
    min_frames: int | None = TEST_LENGTH,
) -> MotionSequence:
    """Import one motion file (BVH via :func:`hmdlib.data.bvh.load_bvh`, ``.npz`` via
    :func:`hmdlib.data.amass.load_amass_npz`), resampled to exactly ``target_fps`` (:func:`resample`;
    ``None``: the source rate).

    ``dataset`` (``"bandai"``, ``"cmu"``, ``"amass"`` or any tag) picks the BVH skeleton map and overrides
    the provenance's dataset tag. ``min_frames``: the shortest clip accepted, counted at the returned rate
    (default L_test = 64, what the preprocessing keeps; ``None``: any length).
    Raises :class:`MotionDataError` naming the file for anything the importer rejects or a frame rate outside
    :data:`SOURCE_FPS_RANGE`; :class:`~hmdlib.errors.ShortClipError` (a MotionDataError holding the clip)
    for a clip shorter than ``min_frames``, with its length and rates.
    """
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        from hmdlib.data.bvh import load_bvh

        skeleton_map = dataset if dataset in ("bandai", "cmu") else "auto"
        sequence = load_bvh(path, skeleton_map=skeleton_map)
    elif path.suffix.lower() == ".npz":
        from hmdlib.data.amass import load_amass_npz

        sequence = load_amass_npz(path)
    else:
        raise ConfigError(f"{path}: not a motion file (expected {', '.join(SOURCE_SUFFIXES)})")
    if dataset is not None and sequence.provenance.dataset != dataset:
        p = sequence.provenance
        sequence = replace(sequence, provenance=Provenance(p.source, dataset, p.licence, p.source_fps))
    check_source_fps(sequence.fps, str(path))
    if target_fps:
        sequence = resample(sequence, target_fps)
    problem = None if min_frames is None else short_clip_problem(sequence, min_frames)
    if problem is not None:
        raise ShortClipError(f"{path}: {problem}", sequence)
    return sequence


def _load_worker(args) -> tuple[str, MotionSequence | None, str | None]:
    path, dataset = args
    try:
        return str(path), load_source(path, dataset), None
    except ShortClipError as exc:  # kept: prepare_sequences counts it and names it among the dropped
        return str(path), exc.sequence, None
    except Exception as exc:  # one bad file is reported and skipped, not fatal to the whole import
        return str(path), None, f"{type(exc).__name__}: {exc}"


def _worker_init() -> None:
    torch.set_num_threads(1)


def _load_all(files: list[Path], dataset: str | None, workers: int, progress: bool):
    jobs = [(f, dataset) for f in files]
    if workers > 1 and len(files) > 1:
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as pool:
            results = pool.map(_load_worker, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
            results = list(_progress(results, len(jobs), progress))
    else:
        results = [_load_worker(j) for j in _progress(jobs, len(jobs), progress)]
    sequences = [s for _, s, err in results if err is None]
    skipped = [{"path": p, "reason": err} for p, _, err in results if err is not None]
    return sequences, skipped


def _progress(iterable, total: int, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc="importing", unit="file")


def prepare_real(
    paths: Sequence[str | Path] | str | Path,
    dataset: str | None = None,
    frame: str = "pelvis",
    cache_dir: str | Path | None = None,
    progress: bool = False,
    *,
    keep_height: bool = True,
    split_seed: int = 0,
    workers: int = 1,
    rebuild: bool = False,
    use_cache: bool = True,
    augment: Sequence[str] = (),
) -> PreparedData:
    """Import AMASS ``.npz`` / BVH files or folders (:func:`discover_sources`), preprocess, cache.

    ``dataset`` tags every file (and picks the BVH skeleton map); by default each importer's tag is used,
    and the test/validation hold-out is drawn per tag. ``workers > 1`` imports files in that many processes.
    The cache key holds each file's name and SHA-256 and the importers' code hashes. Files that fail to
    import are listed in ``manifest["skipped"]``; if none imports, :class:`MotionDataError`. ``augment``: the
    levers of :mod:`hmdlib.data.augment`, applied to the training clips (:func:`prepare_sequences`).
    """
    levers = check_levers(augment)
    files = discover_sources(paths)
    if not (isinstance(workers, int) and workers >= 1):
        raise ConfigError(f"workers: must be a positive integer, got {workers!r}")
    options = _preprocess_options(frame, keep_height, split_seed)
    spec = {
        "files": [[f.name, cache.hash_file(f)] for f in files],
        "dataset": dataset,
        "preprocess": options,
        "code": cache.code_fingerprint(_CORE_MODULES + _REAL_MODULES),
    }
    if levers:  # only then, so that the cache entries of unaugmented data keep their keys
        spec["augment"] = [list(levers), cache.code_fingerprint(("hmdlib.data.augment", *_SYNTHETIC_MODULES))]

    def build() -> PreparedData:
        sequences, skipped = _load_all(files, dataset, workers, progress)
        if not sequences:
            reasons = "; ".join(f"{s['path']}: {s['reason']}" for s in skipped[:3])
            raise MotionDataError(
                f"prepare_real: none of the {len(files)} files could be imported ({reasons})"
            )
        data = prepare_sequences(
            sequences, frame=frame, keep_height=keep_height, split_seed=split_seed, augment=levers
        )
        data.manifest["sources"] = [str(f) for f in files]
        data.manifest["skipped"] = skipped
        return data

    return prepare_cached("real", spec, build, cache_dir, rebuild, use_cache)
