"""The checkpoint file: its format, writing and reading it, and the weights one run takes from another's.

Below both the models and the training layer: :func:`hmdlib.models.build_model` loads a frozen decoder
through :func:`load_decoder_state`, and :mod:`hmdlib.training.checkpoint` (which re-exports these names)
writes and loads whole runs. Nothing here imports a model or the training code.

A checkpoint is a ``torch.save`` dict (loadable with ``weights_only=True``) holding

* ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the :class:`~hmdlib.training.RunConfig` as a dict),
  ``config_hash``, ``manifest_hash`` (of the data), ``seed``, ``code_version`` (``hmdlib.__version__`` and the
  git commit when the package lives in a git checkout), ``decoder_checkpoint_sha256`` (of the frozen
  decoder's checkpoint: settings 3, 4, and 0 with a ``decoder_checkpoint``);
* ``model_state``: the best weights so far (by validation loss); ``metrics`` (of those weights),
  ``history`` (one dict per epoch), ``finished``;
* ``resume``: what an interrupted run needs to continue bit for bit: the latest weights, the optimiser
  state, the states of the shuffling and sampling generators, the epoch counter, the early-stopping state.

The file is sealed (:mod:`hmdlib.sealed_file`): the zip comment at its end holds the SHA-256 of its bytes, and
:func:`read_checkpoint` checks it before unpickling anything, so a flipped, cut or inserted byte anywhere is a
:class:`~hmdlib.errors.CheckpointError` naming the file, never weights read wrong. The file is still a plain
``torch.save`` archive (``torch.load(path, weights_only=True)`` reads it). Checkpoints written before the seal
(no zip comment) are read as before, unchecked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from hmdlib.errors import CheckpointError, ConfigError
from hmdlib.sealed_file import SealError, read_sealed, write_sealed

__all__ = [
    "CHECKPOINT_FORMAT",
    "save_checkpoint",
    "read_checkpoint",
    "checkpoint_config",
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
# the hyperparameters a frozen part must share with the config that loads it
_ARCHITECTURE_FIELDS = (
    "latent_dim",
    "num_blocks",
    "hidden_dim",
    "activation",
    "normalization",
    "predict_root_translation",
)


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically, sealed with its SHA-256 (:func:`hmdlib.sealed_file.write_sealed`)."""
    write_sealed(path, payload)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict at ``path``, its content hash and required keys checked.

    Raises CheckpointError naming the file when it is missing, damaged (any changed byte), truncated, not a
    torch file or not an hmdlib checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload, _ = read_sealed(path, allow_unsealed=True)
    except SealError as exc:
        raise CheckpointError(f"checkpoint {path} is {exc}") from None
    except Exception as exc:  # unreadable, or an unsealed file that is corrupt or not a torch file
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an hmdlib checkpoint (format {CHECKPOINT_FORMAT!r})")
    missing = [k for k in _REQUIRED if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the entries {missing}")
    return payload


def checkpoint_config(payload: dict[str, Any], path: str | Path, config_type):
    """The config stored in a checkpoint, read by ``config_type.from_dict`` (a :class:`RunConfig` class).

    Raises CheckpointError naming the file when the stored config is invalid.
    """
    try:
        return config_type.from_dict(payload["config"], origin=f"checkpoint {path}")
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {path} holds an invalid config: {exc}") from None


def load_decoder_state(path: str | Path, config) -> dict[str, torch.Tensor]:
    """The decoder weights that ``config`` freezes, checked against it: those of a setting-0 checkpoint for
    settings 3 and 4, of a checkpoint of any setting for setting 0 (a full-body encoder for its decoder).

    config: the :class:`~hmdlib.training.RunConfig` that loads them. Raises CheckpointError when the file is
    of the wrong setting or its decoder differs in shape or frame.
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
    source = checkpoint_config(payload, path, type(config))
    if require_setting_0 and source.setting != 0:
        raise CheckpointError(
            f"decoder checkpoint {path} is from setting {source.setting}, expected setting 0"
        )
    diff = {
        f: (getattr(source, f), getattr(config, f))
        for f in _ARCHITECTURE_FIELDS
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
