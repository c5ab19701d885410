"""Data preparation from scratch against loading from the cache, and what the window index saves.

    .venv/bin/python benchmarks/bench_data.py [--workers 2] [--minutes 30] [--bandai PATH] [--skip-bandai]

1. Synthetic default set (``prepare_synthetic(minutes=30, seed=0)``): generate + preprocess + write the
   cache, against loading the cached entry (target: under 2 s).
2. Bandai Namco BVH (all files under ``../shared/data/bandai``): import + preprocess + write from scratch
   with ``--workers`` processes (target: under 2 min on 2 cores) against one process, and against the cached
   load (which still hashes every source file, ~110 MB, to detect changes).
3. Storage: frames stored once + per-window indices and transforms, against materialising every window.
4. Batch assembly: one gather + one matmul (``MotionWindows.batch``) against forward kinematics per batch.

Every cache lives in a temporary folder outside the repository (derived real data never enter it).
Each timing is one wall-clock run (the from-scratch steps are too long to repeat); run on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from hmdlib.data import prepare_real, prepare_synthetic
from hmdlib.skeleton import forward_kinematics

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _line(what: str, ours: float, reference: float, unit: str = "s") -> None:
    print(f"{what:<58s} {ours:9.3f} {unit} vs {reference:9.3f} {unit}   ratio {reference / ours:7.1f}x")


def _storage(data) -> tuple[int, int]:
    """Bytes held (frames once + per-window index/transform) and bytes if every window were materialised."""
    held = windows = 0
    for w in (data.train, data.validation, data.test):
        per_frame = 22 * (16 + 9) * 4
        held += w.num_frames * per_frame + len(w) * (16 * 4 + 2 * 8)
        windows += len(w) * w.length * per_frame
    return held, windows


def _batch_speed(windows, batch_size: int = 256, repeats: int = 20) -> tuple[float, float]:
    g = torch.Generator().manual_seed(0)
    idx = [torch.randint(len(windows), (batch_size,), generator=g) for _ in range(repeats)]
    ours, ref = [], []
    for i in idx:
        t0 = time.perf_counter()
        windows.batch(i)
        ours.append(time.perf_counter() - t0)
        b = windows.batch(i)
        t0 = time.perf_counter()
        forward_kinematics(b.local_rotations, b.global_poses[..., 0, :3, 3])  # FK of the same batch
        ref.append(time.perf_counter() - t0)
    return statistics.median(ours), statistics.median(ref)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--bandai", type=Path, default=ROOT.parent / "shared" / "data" / "bandai")
    parser.add_argument("--skip-bandai", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"# bench_data: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {args.threads}"
    )

    with tempfile.TemporaryDirectory(prefix="hmd_bench_") as tmp:
        built, t_build = _timed(lambda: prepare_synthetic(minutes=args.minutes, seed=0, cache_dir=tmp))
        loaded, t_load = _timed(lambda: prepare_synthetic(minutes=args.minutes, seed=0, cache_dir=tmp))
        assert loaded.from_cache and loaded.manifest_hash == built.manifest_hash
        size = (loaded.cache_path / "data.pt").stat().st_size
        print(f"synthetic {args.minutes:g} min: {built}  cache file {size / 2**20:.1f} MiB")
        _line(f"synthetic {args.minutes:g} min: cached load vs generate+prepare", t_load, t_build)
        held, materialised = _storage(loaded)
        _line(
            "synthetic: bytes stored vs all windows materialised", held / 2**20, materialised / 2**20, "MiB"
        )
        ours, ref = _batch_speed(loaded.train)
        _line("batch of 256 x 16 frames: gather+matmul vs FK of the batch", ours * 1e3, ref * 1e3, "ms")

        if args.skip_bandai or not args.bandai.is_dir():
            print(f"bandai: skipped ({args.bandai} not found)" if not args.skip_bandai else "bandai: skipped")
            return
        if args.workers > 1:  # the same import in one process, for the ratio (cache not touched)
            _, t_serial = _timed(lambda: prepare_real([args.bandai], workers=1, use_cache=False))
        scratch, t_scratch = _timed(lambda: prepare_real([args.bandai], cache_dir=tmp, workers=args.workers))
        if args.workers > 1:
            _line(f"bandai from scratch: {args.workers} worker processes vs 1", t_scratch, t_serial)
        cached, t_cached = _timed(lambda: prepare_real([args.bandai], cache_dir=tmp, workers=args.workers))
        assert cached.from_cache and cached.manifest_hash == scratch.manifest_hash
        n_files = len(scratch.manifest["sources"])
        print(f"bandai: {n_files} files, {scratch}, skipped {len(scratch.manifest['skipped'])}")
        print(f"bandai from scratch with {args.workers} worker(s): {t_scratch:.1f} s (target < 120 s)")
        _line("bandai: cached load (with source hashing) vs from scratch", t_cached, t_scratch)


if __name__ == "__main__":
    main()
