"""Checkpoints of training runs: one file per run, written atomically, loaded strictly.

The file format, writing and reading it, and the frozen parts one run loads from another
(:func:`save_checkpoint`, :func:`read_checkpoint`, :func:`load_decoder_state`, :func:`load_model0_state`) live
in :mod:`hmdlib.checkpoint_io`, below the models and the training layer, and are re-exported here. This
module adds what needs both: :func:`load_checkpoint` (the model of a checkpoint) and :func:`code_version`.
Every checkpoint file is sealed with the SHA-256 of its bytes and checked on reading (:mod:`hmdlib.sealed_file`).

Besides the entries :mod:`hmdlib.checkpoint_io` lists, a checkpoint written by :func:`hmdlib.training.train`
holds ``lr_segments``: the learning-rate schedule its epochs followed, one ``{"start_epoch": s,
"max_epochs": E}`` per segment (a run trained in one go has the one segment ``{0, max_epochs}``; each
continuation to a larger ``max_epochs`` appends one starting at the epochs already trained). Under a cosine
schedule an epoch e (1-based) after s trained at ``lr (1 + cos(pi (e - 1 - s) / (E - s))) / 2``; each history
entry's ``lr`` is the rate it used. A checkpoint without the entry (written before it existed) trained in one
go. ``load_checkpoint``'s metadata carries it.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

import torch

import hmdlib
from hmdlib.checkpoint_io import (
    CHECKPOINT_FORMAT,
    checkpoint_config,
    load_decoder_state,
    load_model0_state,
    read_checkpoint,
    save_checkpoint,
)
from hmdlib.data.cache import hash_file
from hmdlib.errors import CheckpointError
from hmdlib.models.vae import build_model
from hmdlib.training.config import RunConfig

__all__ = [
    "CHECKPOINT_FORMAT",
    "checkpoint_config",
    "code_version",
    "file_sha256",
    "save_checkpoint",
    "read_checkpoint",
    "load_checkpoint",
    "load_decoder_state",
    "load_model0_state",
]


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, str]:
    """``{"hmdlib": __version__, "git_commit": <sha or "">}`` of the running code."""
    commit = ""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(hmdlib.__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        if out.returncode == 0:
            commit = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {"hmdlib": hmdlib.__version__, "git_commit": commit}


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (:func:`hmdlib.data.cache.hash_file`, the one file hasher)."""
    return hash_file(path)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"):
    """``(model, config, metadata)`` from a checkpoint: the model in eval mode with its best weights,
    loaded with ``strict=True``.

    metadata: every entry but the weights and the resume state (manifest_hash, metrics, history, ...).
    Raises CheckpointError naming the file when it is missing, corrupt or does not fit the model.
    """
    path = Path(path)
    payload = read_checkpoint(path)
    config = checkpoint_config(payload, path, RunConfig)
    model = build_model(config, load_decoder=False)  # the frozen decoder's weights are in model_state
    try:
        model.load_state_dict(payload["model_state"], strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} does not match the model of its config: {exc}") from None
    model.to(device).eval()
    metadata = {k: v for k, v in payload.items() if k not in ("model_state", "resume")}
    return model, config, metadata
