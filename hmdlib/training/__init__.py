"""Training: the run configuration, the loop with validation and early stopping, checkpoints."""

from hmdlib.training.checkpoint import CHECKPOINT_FORMAT, code_version, load_checkpoint, save_checkpoint
from hmdlib.training.config import PAPER_GRID, SETTINGS, RunConfig, load_config
from hmdlib.training.loop import (
    CHECKPOINT_NAME,
    TrainResult,
    evaluate_objective,
    objective_function,
    resolve_device,
    train,
    train_or_load,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_NAME",
    "PAPER_GRID",
    "SETTINGS",
    "RunConfig",
    "TrainResult",
    "code_version",
    "evaluate_objective",
    "objective_function",
    "load_checkpoint",
    "load_config",
    "resolve_device",
    "save_checkpoint",
    "train",
    "train_or_load",
]
