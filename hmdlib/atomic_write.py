"""Atomic file writes: after a crash a file holds its old content or its new content, never a mix.

Every writer of hmdlib goes through :func:`atomic_open` (checkpoints, the data cache, evaluation and sweep
results): it writes to a temporary file in the target's folder (``.<name>.<random>.tmp``), flushes and
``fsync``-s it, then moves it onto the target with ``os.replace`` (atomic within one file system, on POSIX and
Windows). On any error the temporary file is removed and the target is left as it was. Missing parent
folders are created. The file gets the permissions ``open()`` would give it (``0o666`` less the umask) or, when
it replaces a file, that file's (:func:`tempfile.mkstemp` alone would make it readable by its owner only).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text", "atomic_write_json"]

_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once: os.umask can only be read by setting it


def _target_mode(path: Path) -> int:
    """The permissions of the file at ``path`` if there is one, else what ``open()`` would create."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        return 0o666 & ~_UMASK


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", encoding: str = "utf-8") -> Iterator[IO]:
    """``with atomic_open(path) as fh: ...``: what the block writes to ``fh`` replaces ``path`` when the
    block exits without an exception; otherwise ``path`` is untouched.

    mode: ``"wb"`` (bytes, e.g. ``torch.save(obj, fh)``) or ``"w"`` (text in ``encoding``, written as given:
    no newline translation).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open: mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, _target_mode(path))
        fh = os.fdopen(fd, "wb") if mode == "wb" else os.fdopen(fd, "w", encoding=encoding, newline="")
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path`` as a :class:`~pathlib.Path`."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically, exactly as given (no newline translation)."""
    with atomic_open(path, "w", encoding=encoding) as fh:
        fh.write(text)
    return Path(path)


def atomic_write_json(
    path: str | os.PathLike, obj: Any, indent: int | None = 2, sort_keys: bool = False
) -> Path:
    """Write ``obj`` as JSON (``json.dumps(obj, indent=indent, sort_keys=sort_keys)`` and a final newline)
    to ``path`` atomically. Non-finite floats are written as ``NaN`` / ``Infinity``, as :mod:`json` does."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")
