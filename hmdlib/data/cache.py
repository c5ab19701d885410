"""A versioned on-disk cache of prepared datasets.

Layout: ``<cache_dir>/prepared/<kind>-<key[:20]>/`` holds ``data.pt`` (``torch.save`` of plain tensors, loaded
with ``weights_only=True``) and ``manifest.json``. The key is the SHA-256 of everything the data depend on
(:func:`cache_key`): the cache format version, the preprocessing parameters, the content hashes of the source
files (or the generator parameters), and a fingerprint of the source code that produced them. Anything
changes -> a new key -> a rebuild; nothing changes -> the entry is reused.

Writes are atomic (:mod:`hmdlib.atomic_write`: temp file in the same folder + ``os.replace``), data first,
manifest last: an entry is complete exactly when its manifest exists and names the size and SHA-256 of
``data.pt``. A truncated or otherwise corrupt entry is detected on load (:class:`CacheMiss` with the reason)
and rebuilt by the caller.

The cache folder is ``$HMD_CACHE_DIR`` or ``~/.cache/hmdlib``, never inside the repository by default.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import os
from collections.abc import Iterable
from pathlib import Path

import torch

from hmdlib.atomic_write import atomic_open, atomic_write_json
from hmdlib.errors import HmdError

__all__ = [
    "CACHE_FORMAT_VERSION",
    "CacheMiss",
    "default_cache_dir",
    "hash_file",
    "code_fingerprint",
    "cache_key",
    "entry_dir",
    "save_entry",
    "load_entry",
]

CACHE_FORMAT_VERSION = 1
DATA_FILE = "data.pt"
MANIFEST_FILE = "manifest.json"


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

    Part of the cache key, so that editing the code that produced the data invalidates the cache.
    """
    out = {}
    for name in module_names:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError:
            continue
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


def save_entry(directory: Path, data: dict, manifest: dict) -> dict:
    """Write ``data`` then ``manifest`` (with the data file's size and hash added) atomically.

    Returns the manifest as written.
    """
    directory = Path(directory)
    with atomic_open(directory / DATA_FILE) as fh:
        torch.save(data, fh)
    manifest = dict(manifest)
    manifest["data_file"] = {
        "name": DATA_FILE,
        "bytes": (directory / DATA_FILE).stat().st_size,
        "sha256": hash_file(directory / DATA_FILE),
    }
    atomic_write_json(directory / MANIFEST_FILE, manifest, indent=1, sort_keys=True)
    return manifest


def load_entry(directory: Path, key: str) -> tuple[dict, dict]:
    """``(data, manifest)`` of a complete, intact entry with this key; raises :class:`CacheMiss` otherwise."""
    directory = Path(directory)
    manifest_path, data_path = directory / MANIFEST_FILE, directory / DATA_FILE
    if not manifest_path.exists():
        raise CacheMiss(f"no cache entry at {directory}")
    try:
        manifest = json.loads(manifest_path.read_text())
        expected = manifest["data_file"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CacheMiss(f"{manifest_path}: unreadable manifest ({exc})", corrupt=True) from None
    if manifest.get("key") != key:
        raise CacheMiss(f"{manifest_path}: key mismatch (entry for another input)", corrupt=True)
    if not data_path.exists():
        raise CacheMiss(f"{data_path}: data file missing", corrupt=True)
    size = data_path.stat().st_size
    if size != expected.get("bytes"):
        raise CacheMiss(
            f"{data_path}: {size} bytes, manifest says {expected.get('bytes')} (truncated?)", corrupt=True
        )
    if hash_file(data_path) != expected.get("sha256"):
        raise CacheMiss(f"{data_path}: content hash differs from the manifest (corrupt)", corrupt=True)
    try:
        data = torch.load(data_path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling/zip error means the entry is unusable
        raise CacheMiss(
            f"{data_path}: cannot be loaded ({type(exc).__name__}: {exc})", corrupt=True
        ) from None
    return data, manifest
