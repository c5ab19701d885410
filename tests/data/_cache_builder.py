"""What the concurrent-cache test runs in each spawned process (a module of its own: spawned children
import it, not the test module)."""

from __future__ import annotations

import os
import time
from pathlib import Path

SPEC = {"what": "toy-concurrent", "n": 4}


def build_or_load(cache_dir: str, builds_log: str, barrier, results, rank: int) -> None:
    """Wait for the others, then ask for the entry of SPEC: the build (if this process runs it) appends a line
    to ``builds_log`` and takes 1.5 s, so the others ask while it runs. Puts (rank, outcome) in ``results``."""
    import torch

    torch.set_num_threads(1)
    from hmdlib.data.datasets import prepare_cached, prepare_sequences
    from tests.data._toy_motion import toy_dataset

    def build():
        with open(builds_log, "a") as fh:
            fh.write(f"{os.getpid()}\n")
        time.sleep(1.5)
        return prepare_sequences(toy_dataset((100, 110, 120, 130)))

    barrier.wait(timeout=120)
    try:
        data = prepare_cached("toy", SPEC, build, cache_dir)
        raw = (Path(data.cache_path) / "data.pt").read_bytes()
        results.put((rank, "ok", data.from_cache, data.manifest_hash, len(raw), data.manifest["log"]))
    except Exception as exc:  # reported to the test, which fails with it
        results.put((rank, "error", f"{type(exc).__name__}: {exc}", None, None, None))


def read_while_rebuilt(cache_dir: str, barrier, results, rank: int, rounds: int) -> None:
    """Either rebuild the entry ``rounds`` times (rank 0) or load it as often as it can meanwhile; a load
    must never find a half-written or mismatched entry. Puts (rank, loads, corrupt reasons)."""
    import torch

    torch.set_num_threads(1)
    from hmdlib.data import cache
    from hmdlib.data.datasets import prepare_cached, prepare_sequences
    from tests.data._toy_motion import toy_dataset

    key = cache.cache_key(SPEC)
    directory = cache.entry_dir(cache_dir, "toy", key)
    barrier.wait(timeout=120)
    loads, corrupt = 0, []
    if rank == 0:
        for _ in range(rounds):
            prepare_cached("toy", SPEC, lambda: prepare_sequences(toy_dataset((100, 110, 120, 130))), cache_dir,
                           rebuild=True)  # fmt: skip
            loads += 1
    else:
        deadline = time.monotonic() + 60
        while loads < 200 and time.monotonic() < deadline:
            try:
                cache.load_entry(directory, key)
                loads += 1
            except cache.CacheMiss as miss:
                if miss.corrupt:
                    corrupt.append(miss.reason)
    results.put((rank, loads, corrupt))
