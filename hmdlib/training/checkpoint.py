"""Checkpoints: one file per run, written atomically, loaded strictly.

A checkpoint is a ``torch.save`` dict (loadable with ``weights_only=True``) holding

* ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the :class:`RunConfig` as a dict), ``config_hash``,
  ``manifest_hash`` (of the data), ``seed``, ``code_version`` (``hmdlib.__version__`` and the git commit
  when the package lives in a git checkout), ``decoder_checkpoint_sha256`` (of the frozen decoder's checkpoint:
  settings 3, 4, and 0 with a ``decoder_checkpoint``);
* ``model_state``: the best weights so far (by validation loss); ``metrics`` (of those weights),
  ``history`` (one dict per epoch), ``finished``;
* ``resume``: what an interrupted run needs to continue bit for bit: the latest weights, the optimiser
  state, the states of the shuffling and sampling generators, the epoch counter, the early-stopping state.
"""

from __future__ import annotations

import functools
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch

import hmdlib
from hmdlib.errors import CheckpointError

__all__ = [
    "CHECKPOINT_FORMAT",
    "code_version",
    "file_sha256",
    "save_checkpoint",
    "read_checkpoint",
    "load_checkpoint",
    "load_decoder_state",
    "load_model0_state",
]

CHECKPOINT_FORMAT = "hmdlib-checkpoint-v1"
_REQUIRED = (
    "format",
    "config",
    "config_hash",
    "manifest_hash",
    "model_state",
    "metrics",
    "history",
    "finished",
)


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
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (temporary file in the same folder + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict at ``path``, checked for the required keys. Raises CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt, truncated, or not a torch file
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an hmdlib checkpoint (format {CHECKPOINT_FORMAT!r})")
    missing = [k for k in _REQUIRED if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the entries {missing}")
    return payload


def _config_from(payload: dict[str, Any], path: Path):
    from hmdlib.errors import ConfigError
    from hmdlib.training.config import RunConfig

    try:
        return RunConfig.from_dict(payload["config"], origin=f"checkpoint {path}")
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {path} holds an invalid config: {exc}") from None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"):
    """``(model, config, metadata)`` from a checkpoint: the model in eval mode with its best weights,
    loaded with ``strict=True``.

    metadata: every entry but the weights and the resume state (manifest_hash, metrics, history, ...).
    Raises CheckpointError naming the file when it is missing, corrupt or does not fit the model.
    """
    from hmdlib.models.vae import build_model

    path = Path(path)
    payload = read_checkpoint(path)
    config = _config_from(payload, path)
    model = build_model(config, load_decoder=False)  # the frozen decoder's weights are in model_state
    try:
        model.load_state_dict(payload["model_state"], strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} does not match the model of its config: {exc}") from None
    model.to(device).eval()
    metadata = {k: v for k, v in payload.items() if k not in ("model_state", "resume")}
    return model, config, metadata


def load_decoder_state(path: str | Path, config) -> dict[str, torch.Tensor]:
    """The decoder weights that ``config`` freezes, checked against it: those of a setting-0 checkpoint for
    settings 3 and 4, of a checkpoint of any setting for setting 0 (a full-body encoder for its decoder).

    Raises CheckpointError when the file is of the wrong setting or its decoder differs in shape or frame.
    """
    return _checked_part(path, config, "decoder", require_setting_0=config.setting != 0)


def load_model0_state(path: str | Path, config, part: str) -> dict[str, torch.Tensor]:
    """The ``part`` ("decoder" or "encoder") weights of a setting-0 checkpoint whose hyperparameters and
    frame match ``config``; the encoder is the full-body teacher of posterior matching.

    Raises CheckpointError when the file is not a model-0 checkpoint or does not fit ``config``.
    """
    return _checked_part(path, config, part, require_setting_0=True)


def _checked_part(path, config, part: str, require_setting_0: bool) -> dict[str, torch.Tensor]:
    if part not in ("decoder", "encoder"):
        raise ValueError(f"part must be 'decoder' or 'encoder', got {part!r}")
    path = Path(path)
    payload = read_checkpoint(path)
    source = _config_from(payload, path)
    if require_setting_0 and source.setting != 0:
        raise CheckpointError(
            f"decoder checkpoint {path} is from setting {source.setting}, expected setting 0"
        )
    fields = (
        "latent_dim",
        "num_blocks",
        "hidden_dim",
        "activation",
        "normalization",
        "predict_root_translation",
    )
    diff = {
        f: (getattr(source, f), getattr(config, f))
        for f in fields
        if getattr(source, f) != getattr(config, f)
    }
    if diff:
        raise CheckpointError(
            f"decoder checkpoint {path} does not fit this config: (checkpoint, config) = {diff}"
        )
    if source.frame != config.frame:
        raise CheckpointError(
            f"decoder checkpoint {path} was trained in the {source.frame!r} frame, not {config.frame!r}"
        )
    prefix = f"{part}."
    return {k[len(prefix) :]: v for k, v in payload["model_state"].items() if k.startswith(prefix)}
