"""Experiments: the paper's hyper-parameter sweep (Section 5.2), on this machine or a Ray cluster, and its
results table."""

from hmdlib.experiments.ray_backend import RayOptions
from hmdlib.experiments.results import read_results, read_rows, write_results
from hmdlib.experiments.sweep import (
    BACKENDS,
    MODEL_IDS,
    PRESETS,
    PlannedRun,
    RunOutcome,
    SweepGrid,
    SweepPreset,
    SweepResult,
    base_config,
    execute_run,
    expand_grid,
    finished_row,
    prepare_sweep_data,
    run_id,
    run_sweep,
)

__all__ = [
    "BACKENDS",
    "MODEL_IDS",
    "PRESETS",
    "PlannedRun",
    "RayOptions",
    "RunOutcome",
    "SweepGrid",
    "SweepPreset",
    "SweepResult",
    "base_config",
    "execute_run",
    "expand_grid",
    "finished_row",
    "prepare_sweep_data",
    "read_results",
    "read_rows",
    "run_id",
    "run_sweep",
    "write_results",
]
