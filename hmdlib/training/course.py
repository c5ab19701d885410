"""The course's five models (notebooks 04 and 05): one place that says where they live and how they train.

``course_models(scale)`` reads ``configs/course/model{0..4}.toml``, scales the data and the epochs by
``scale``, trains each model once with :func:`~hmdlib.training.train_or_load` (model 0 first: models 3
and 4 freeze its decoder) and returns them. Checkpoints live in the cache directory
(``$HMD_CACHE_DIR`` or ``~/.cache/hmdlib``), under ``course/<config name>_x<scale>``, never in the repository,
so every notebook that calls this with the same ``scale`` shares the same five models.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from hmdlib.data import PreparedData, default_cache_dir, prepare_synthetic
from hmdlib.errors import ConfigError
from hmdlib.training.config import RunConfig
from hmdlib.training.loop import CHECKPOINT_NAME, TrainResult, train_or_load

__all__ = ["COURSE_CONFIG_DIR", "CourseModels", "course_configs", "course_models"]

COURSE_CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "course"
"""``configs/course`` of the source checkout (hmdlib is installed editable by ``scripts/dev.sh``)."""

SETTINGS = (0, 1, 2, 3, 4)


@dataclass
class CourseModels:
    """The five trained course models with the data they were trained on."""

    configs: dict[int, RunConfig]
    run_dirs: dict[int, Path]
    data: PreparedData
    results: dict[int, TrainResult]

    @property
    def models(self) -> dict[int, torch.nn.Module]:
        """Setting -> trained model, in eval mode."""
        return {s: r.model.eval() for s, r in self.results.items()}


def course_configs(
    scale: int = 1, config_dir: str | Path | None = None, cache_dir: str | Path | None = None
) -> tuple[dict[int, RunConfig], dict[int, Path]]:
    """The five course configs scaled by ``scale`` (data minutes and epochs) and their run directories."""
    if not (isinstance(scale, int) and scale >= 1):
        raise ConfigError(f"course scale must be a positive integer, got {scale!r}")
    config_dir = Path(config_dir) if config_dir is not None else COURSE_CONFIG_DIR
    if not config_dir.is_dir():
        raise ConfigError(f"course configs not found in {config_dir} (pass config_dir=...)")
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    configs, run_dirs = {}, {}
    for s in SETTINGS:
        c = RunConfig.from_toml(config_dir / f"model{s}.toml")
        if c.setting != s:
            raise ConfigError(f"{config_dir / f'model{s}.toml'}: setting is {c.setting}, expected {s}")
        configs[s] = c.replace(data_minutes=c.data_minutes * scale, max_epochs=c.max_epochs * scale)
        run_dirs[s] = root / "course" / f"{c.name}_x{scale}"
    for s in (3, 4):  # the frozen decoder is model 0's
        configs[s] = configs[s].replace(decoder_checkpoint=str(run_dirs[0] / CHECKPOINT_NAME))
    return configs, run_dirs


def course_models(
    scale: int = 1,
    config_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> CourseModels:
    """Train (once) or load the five course models; see the module docstring."""
    configs, run_dirs = course_configs(scale, config_dir, cache_dir)
    c0 = configs[0]
    data = prepare_synthetic(minutes=c0.data_minutes, seed=c0.data_seed, frame=c0.frame, cache_dir=cache_dir)
    results = {s: train_or_load(configs[s], data, run_dirs[s], progress=progress) for s in SETTINGS}
    return CourseModels(configs=configs, run_dirs=run_dirs, data=data, results=results)
