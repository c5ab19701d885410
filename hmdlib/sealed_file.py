"""``torch.save`` files sealed with the SHA-256 of their own bytes, so that any changed byte is detected on load.

A ``torch.save`` file is a zip archive, and a zip archive ends with a record that may carry a comment. The
seal is that comment: ``hmdlib-sha256:<64 hex digits>``, the SHA-256 of every byte before the comment's
2-byte length field. On reading, the length field must equal the seal's length, the seal must be well
formed, and the digest must match: a flipped, cut or inserted byte anywhere in the file fails one of the
three. The file stays an ordinary zip and ``torch.load(path, weights_only=True)`` reads it as before.

The bytes are deterministic: the object is serialised to memory (``torch.save`` names the archive's top
folder after the file it writes to; in memory the name is always ``archive``), so equal content gives equal
files. Used by the training checkpoints (:mod:`hmdlib.checkpoint_io`) and the data cache
(:mod:`hmdlib.data.cache`).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any

import torch

from hmdlib.atomic_write import atomic_write_bytes

__all__ = ["SEAL_PREFIX", "SealError", "sealed_bytes", "write_sealed", "unseal", "read_sealed"]

SEAL_PREFIX = b"hmdlib-sha256:"
_SEAL_LENGTH = len(SEAL_PREFIX) + 64
_EOCD = b"PK\x05\x06"  # the zip's end-of-central-directory record: 22 bytes, then the comment
_EOCD_SIZE = 22


class SealError(ValueError):
    """The file's seal is absent, malformed or does not match its bytes. Callers turn it into their own
    error type (CheckpointError, a cache miss) with the file's name; ``unsealed``: the file is a complete zip
    with no comment at all (written before files were sealed), not a damaged sealed one."""

    def __init__(self, reason: str, unsealed: bool = False):
        super().__init__(reason)
        self.unsealed = unsealed


def sealed_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` as bytes with the seal in the zip comment (deterministic for equal content)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    raw = buffer.getvalue()
    if (
        raw[-_EOCD_SIZE : -_EOCD_SIZE + 4] != _EOCD or raw[-2:] != b"\x00\x00"
    ):  # pragma: no cover - torch's format
        raise RuntimeError("torch.save wrote no plain end-of-central-directory record; cannot seal")
    body = raw[:-2]
    return body + _SEAL_LENGTH.to_bytes(2, "little") + SEAL_PREFIX + hashlib.sha256(body).hexdigest().encode()


def write_sealed(path: str | Path, obj: Any) -> str:
    """Write ``obj`` sealed to ``path`` atomically (:func:`hmdlib.atomic_write.atomic_write_bytes`).
    Returns the file's digest (the seal's 64 hex digits)."""
    data = sealed_bytes(obj)
    atomic_write_bytes(path, data)
    return data[-64:].decode()


def unseal(raw: bytes) -> str:
    """The digest of sealed bytes ``raw``, checked; raises :class:`SealError` with the reason otherwise."""
    if len(raw) < _EOCD_SIZE + _SEAL_LENGTH:
        raise SealError(f"truncated: {len(raw)} bytes, too short for a sealed file")
    seal = raw[-_SEAL_LENGTH:]
    length = raw[-_SEAL_LENGTH - 2 : -_SEAL_LENGTH]
    start = raw[-_SEAL_LENGTH - _EOCD_SIZE : -_SEAL_LENGTH - _EOCD_SIZE + 4]
    if not (seal.startswith(SEAL_PREFIX) and length == _SEAL_LENGTH.to_bytes(2, "little") and start == _EOCD):
        if raw[-_EOCD_SIZE : -_EOCD_SIZE + 4] == _EOCD and raw[-2:] == b"\x00\x00":
            raise SealError("no content hash (a file written before hmdlib sealed its files)", unsealed=True)
        raise SealError("truncated or damaged: its content hash (SHA-256, at the end of the file) is missing")
    digest = seal[len(SEAL_PREFIX) :].decode("latin-1")
    actual = hashlib.sha256(raw[: -_SEAL_LENGTH - 2]).hexdigest()
    if actual != digest:
        raise SealError(
            f"damaged: its content hash (SHA-256) does not match its bytes (stored {digest[:16]}..., "
            f"computed {actual[:16]}...): a byte changed since it was written"
        )
    return digest


def read_sealed(path: str | Path, allow_unsealed: bool = False) -> tuple[Any, str | None]:
    """``(object, digest)`` from a sealed file, loaded with ``weights_only=True`` after the seal is checked.

    allow_unsealed: also read a complete zip without a seal (digest ``None``): files written before
    sealing. Raises :class:`SealError` (seal) or ``OSError`` (reading); any error of ``torch.load`` on bytes
    whose seal holds propagates.
    """
    raw = Path(path).read_bytes()
    try:
        digest: str | None = unseal(raw)
    except SealError as exc:
        if not (exc.unsealed and allow_unsealed):
            raise
        digest = None
    return torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True), digest
