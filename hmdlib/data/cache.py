"""A versioned on-disk cache of prepared datasets.

Layout: ``<cache_dir>/prepared/<kind>-<key[:20]>/data.pt``: one file holding both the manifest (as JSON text)
and the data (plain tensors), a ``torch.save`` archive loaded with ``weights_only=True`` and sealed with the
SHA-256 of its own bytes (:mod:`hmdlib.sealed_file`). The key is the SHA-256 of everything the data depend
on (:func:`cache_key`): the cache format version, the preprocessing parameters, the content hashes of the
source files (or the generator parameters), and a fingerprint of the source code that produced them.
Anything changes -> a new key -> a rebuild; nothing changes -> the entry is reused.

* **One atomic commit.** Data and manifest are one file, written by :mod:`hmdlib.atomic_write` (temporary
  file in the same folder, fsync, ``os.replace``): an entry is there completely or not at all.
* **Deterministic bytes.** The file is serialised in memory, so equal content gives equal bytes (a second
  builder's entry is the first one's, byte for byte; nothing reads a half-replaced mix as "corrupt").
* **Built once.** :func:`entry_lock` holds an exclusive ``fcntl.flock`` on ``<entry>.lock`` beside the
  folder while an entry is built; a second process asking for the same entry waits, then loads what the
  first one wrote (:func:`hmdlib.data.datasets.prepare_cached`). Where ``fcntl`` does not exist (Windows)
  the lock is a no-op and concurrent builders each build (the result is still atomic and identical).

A truncated, damaged or foreign entry is detected on load (:class:`CacheMiss` with the reason) and rebuilt
by the caller. The cache folder is ``$HMD_CACHE_DIR`` or ``~/.cache/hmdlib``, never inside the repository by
default.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import inspect
import json
import os
from collections.abc import Iterable, Iterator
from datetime import datetime, timezone
from pathlib import Path

from hmdlib.atomic_write import atomic_write_bytes
from hmdlib.errors import HmdError
from hmdlib.sealed_file import SealError, read_sealed, sealed_bytes

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = [
    "CACHE_FORMAT_VERSION",
    "CacheMiss",
    "default_cache_dir",
    "hash_file",
    "code_fingerprint",
    "cache_key",
    "entry_dir",
    "entry_lock",
    "save_entry",
    "load_entry",
]

CACHE_FORMAT_VERSION = 2
"""2: manifest and data in one sealed file (1: ``data.pt`` and ``manifest.json`` apart)."""
DATA_FILE = "data.pt"


class CacheMiss(HmdError):
    """No usable cache entry; ``reason`` says why (absent, corrupt, incompatible)."""

    def __init__(self, reason: str, corrupt: bool = False):
        super().__init__(reason)
        self.reason = reason
        self.corrupt = corrupt


def default_cache_dir() -> Path:
    """``$HMD_CACHE_DIR`` if set, else ``~/.cache/hmdlib``."""
    env = os.environ.get("HMD_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "hmdlib"


def hash_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def code_fingerprint(module_names: Iterable[str]) -> dict[str, str]:
    """SHA-256 (first 16 hex digits) of the source file of each importable module; absent ones are skipped.

    Part of the cache key, so that editing the code that produced the data invalidates the cache. A module
    names further modules whose code decides its output in ``FINGERPRINT_MODULES`` (the importers:
    ``hmdlib.geometry.so3``); those are hashed too, so a module only the importers compute with changes the
    real-data key and not the synthetic one.
    """
    out, seen = {}, set()
    pending = list(module_names)
    while pending:
        name = pending.pop(0)
        if name in seen:
            continue
        seen.add(name)
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError:
            continue
        pending.extend(getattr(module, "FINGERPRINT_MODULES", ()))
        try:
            source = inspect.getsourcefile(module)
        except TypeError:  # built-in or synthetic module object without a file
            source = None
        if source:
            out[name] = hash_file(source)[:16]
    return out


def cache_key(spec: dict) -> str:
    """SHA-256 of the canonical JSON of ``spec`` (sorted keys) plus the cache format version."""
    payload = json.dumps({"format": CACHE_FORMAT_VERSION, **spec}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()


def entry_dir(cache_dir: str | Path | None, kind: str, key: str) -> Path:
    """Folder of one cache entry."""
    return Path(cache_dir or default_cache_dir()) / "prepared" / f"{kind}-{key[:20]}"


@contextlib.contextmanager
def entry_lock(directory: Path) -> Iterator[None]:
    """``with entry_lock(directory): ...`` holds an exclusive lock on the entry (``<directory>.lock``, an
    ``fcntl.flock``: released when the block ends or the process dies) so that one process builds it while
    others wait. The lock file stays (removing it would let a waiter and a newcomer lock different files)."""
    directory = Path(directory)
    if fcntl is None:  # pragma: no cover - Windows
        yield
        return
    directory.parent.mkdir(parents=True, exist_ok=True)
    with open(directory.with_name(directory.name + ".lock"), "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def save_entry(directory: Path, data: dict, manifest: dict) -> dict:
    """Write ``data`` and ``manifest`` (JSON-able) as one sealed file, atomically.

    Returns the manifest with ``data_file`` (name, bytes, SHA-256 of the file) added, as :func:`load_entry`
    returns it.
    """
    directory = Path(directory)
    created = manifest.get("created")
    # the creation time is the file's own (its mtime, read back by load_entry), so that equal content gives
    # equal bytes whenever it is built
    stored = {k: v for k, v in manifest.items() if k not in ("data_file", "created")}
    text = json.dumps(stored, indent=1, sort_keys=True, default=str)
    raw = sealed_bytes({"format": CACHE_FORMAT_VERSION, "manifest": text, "data": data})
    atomic_write_bytes(directory / DATA_FILE, raw)
    out = json.loads(text)
    if created is not None:
        out["created"] = created
    out["data_file"] = {"name": DATA_FILE, "bytes": len(raw), "sha256": raw[-64:].decode("latin-1")}
    return out


def load_entry(directory: Path, key: str) -> tuple[dict, dict]:
    """``(data, manifest)`` of a complete, intact entry with this key; raises :class:`CacheMiss` otherwise."""
    directory = Path(directory)
    data_path = directory / DATA_FILE
    if not data_path.exists():
        raise CacheMiss(f"no cache entry at {directory}")
    try:
        payload, digest = read_sealed(data_path)
    except SealError as exc:
        raise CacheMiss(f"{data_path}: {exc}", corrupt=True) from None
    except Exception as exc:  # unreadable, or a sealed file torch cannot load
        raise CacheMiss(
            f"{data_path}: cannot be loaded ({type(exc).__name__}: {exc})", corrupt=True
        ) from None
    try:
        if payload.get("format") != CACHE_FORMAT_VERSION:
            raise ValueError(f"cache format {payload.get('format')!r}, expected {CACHE_FORMAT_VERSION}")
        manifest, data = json.loads(payload["manifest"]), payload["data"]
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise CacheMiss(f"{data_path}: not a cache entry of this version ({exc})", corrupt=True) from None
    if manifest.get("key") != key:
        raise CacheMiss(f"{data_path}: key mismatch (entry for another input)", corrupt=True)
    stat = data_path.stat()
    manifest["created"] = datetime.fromtimestamp(stat.st_mtime, timezone.utc).isoformat(timespec="seconds")
    manifest["data_file"] = {"name": DATA_FILE, "bytes": stat.st_size, "sha256": digest}
    return data, manifest
