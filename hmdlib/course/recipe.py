"""The recipe of the course's shipped models: which runs, on which world, trained how.

Every model a notebook uses is listed in :func:`course_runs` and trained once, offline, by
:func:`train_course` (``hmd course train``): each run trains into ``<cache>/course-train/<name>`` with
:func:`~hmdlib.training.train_or_load` (resumable: an interrupted recipe continues where it stopped, a
finished run is loaded), then is exported to ``hmdlib/course/weights`` (:mod:`hmdlib.course.shipped`) with
its manifest and test metrics.

| runs | world | what for |
|---|---|---|
| ``model0`` ... ``model4`` | course world, 60 min | the five settings (notebooks 04, 05) |
| ``model4_posterior_matching``, ``model4_matched_variance`` | course world | encoders that cover the ambiguity (05) |
| ``model2_headset`` | course world, headset frame | model 2 for a live stream (``hmd stream --model``) |
| ``mlp16`` | course world | the 16-frame MLP baseline (04) |
| ``beta_model0_b*`` (7 betas), ``beta_model1_b*`` (5) | beta world, 20 min | the beta sweep (03) |
| ``real_model0`` ... ``real_model4``, ``real_model4_matched_variance``, ``real_mlp16``, ``real_mean`` | Bandai | real motion (07) |

The ``real_*`` runs are trained on the Bandai Namco data of ``../shared/data`` (CC BY-NC 4.0): they are not
package data but live beside the shipped real clips in the repository's :data:`REAL_SAMPLE_DIR` (``models/``),
under the data's licence; training them needs ``../shared/data``, using them does not.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from hmdlib.course.shipped import (
    CHECK_STRIDE,
    course_metrics,
    half_precision,
    weights_dir,
    world_fingerprint,
    write_shipped,
)
from hmdlib.data import PreparedData, default_cache_dir, prepare_real, prepare_synthetic
from hmdlib.errors import ConfigError
from hmdlib.evaluation.baselines import Baseline, baseline_from_state, build_baseline
from hmdlib.training.checkpoint import code_version
from hmdlib.training.config import RunConfig
from hmdlib.training.loop import CHECKPOINT_NAME, TrainResult, train_or_load

__all__ = [
    "CONFIG_DIR",
    "REAL_SAMPLE_DIR",
    "REAL_MLP_OPTIONS",
    "real_models_dir",
    "WORLDS",
    "BETAS",
    "BETAS_BEYOND",
    "MLP_OPTIONS",
    "CourseRun",
    "course_runs",
    "course_world",
    "export_course",
    "package_runs",
    "train_course",
]

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""The course's TOML configs, package data (a non-editable install has them)."""

WORLDS = {
    "course": {"minutes": 60.0, "seed": 0, "frame": "pelvis"},
    "beta": {"minutes": 20.0, "seed": 0, "frame": "pelvis"},
    "course_headset": {"minutes": 60.0, "seed": 0, "frame": "headset"},
    "bandai": {"sources": ["bandai"], "frame": "pelvis"},
}
"""The worlds of the course: synthetic ones, ``prepare_synthetic(**WORLDS[name])``, and ``bandai``, the real
Bandai Namco data of ``../shared/data`` split by sequence (``prepare_real(["bandai"])``). ``course_headset`` is
the course world in the headset frame (no pelvis needed at run time: what a live stream has, ``hmd stream``)."""

REAL_SAMPLE_DIR = Path(os.environ.get("HMD_REAL_SAMPLE") or Path(__file__).resolve().parents[2] / "real_sample")
"""The repository's real-motion sample (``$HMD_REAL_SAMPLE`` overrides): held-out Bandai Namco and CMU clips and
the ``real_*`` models, with their licences (real_sample/README.md). Not installed with the package."""


def real_models_dir(folder: str | Path | None = None) -> Path:
    """``folder``, else ``REAL_SAMPLE_DIR / "models"``: where the ``real_*`` runs are exported and loaded."""
    return Path(folder) if folder is not None else REAL_SAMPLE_DIR / "models"


BETAS = (1e-4, 0.01, 0.1, 1.0, 5.0)
"""The paper's beta grid (Section 5.2)."""
BETAS_BEYOND = (50.0, 500.0)
"""Past the grid, where the posterior collapses (notebook 03, model 0 only)."""

MLP_OPTIONS = {
    "history": 16,
    "width": 512,
    "depth": 3,
    "frame": "pelvis",
    "learning_rate": 3e-4,
    "max_epochs": 40,
    "patience": 8,
}
"""The 16-frame MLP regressor of notebook 04 (``MLPRegressorBaseline``), in the models' (pelvis) frame. At the
baseline's default learning rate (1e-3) its validation loss diverged at epoch 6 on the course world; 3e-4 trains it
smoothly."""

REAL_MLP_OPTIONS = {**MLP_OPTIONS, "max_epochs": 100, "patience": 10}
"""The same MLP on Bandai, with a budget long enough that its own early stopping ends it (a capped baseline would
flatter the VAEs)."""


@dataclass(frozen=True)
class CourseRun:
    """One shipped model: its name, world, and either a VAE ``config`` or a ``baseline``'s ``options``."""

    name: str
    world: str
    config: RunConfig | None = None
    options: dict = field(default_factory=dict)
    decoder_from: str | None = None  # the run whose decoder this one freezes (model 0)
    baseline: str = "mlp"  # without a config: the baseline fitted (hmdlib.evaluation.build_baseline)

    @property
    def kind(self) -> str:
        return "vae" if self.config is not None else self.baseline

    @property
    def real(self) -> bool:
        """Trained on real motion: exported to :func:`real_models_dir`, not to the package's weights."""
        return "sources" in WORLDS[self.world]


def course_world(name: str = "course", cache_dir: str | Path | None = None) -> PreparedData:
    """The prepared (cached) synthetic world ``name`` of :data:`WORLDS`."""
    if name not in WORLDS:
        raise ConfigError(f"course world: unknown world {name!r}; choose one of {', '.join(WORLDS)}")
    world = WORLDS[name]
    if "sources" in world:
        return prepare_real(world["sources"], frame=world["frame"], cache_dir=cache_dir)
    return prepare_synthetic(**world, cache_dir=cache_dir)


def _beta_name(setting: int, beta: float) -> str:
    return f"beta_model{setting}_b{beta:g}"


def course_runs(config_dir: str | Path | None = None) -> dict[str, CourseRun]:
    """Every shipped run, in training order (model 0 before the runs that freeze its decoder)."""
    config_dir = Path(config_dir) if config_dir is not None else CONFIG_DIR
    if not config_dir.is_dir():
        raise ConfigError(f"course configs not found in {config_dir}")
    runs: dict[str, CourseRun] = {}
    for s in range(5):
        c = RunConfig.from_toml(config_dir / f"model{s}.toml")
        if c.setting != s:
            raise ConfigError(f"{config_dir / f'model{s}.toml'}: setting is {c.setting}, expected {s}")
        runs[f"model{s}"] = CourseRun(
            f"model{s}", "course", c, decoder_from="model0" if s in (3, 4) else None
        )
    for objective in ("posterior_matching", "matched_variance"):
        c = runs["model4"].config.replace(
            name=f"course_model4_{objective}", objective=objective, max_epochs=15
        )
        runs[f"model4_{objective}"] = CourseRun(f"model4_{objective}", "course", c, decoder_from="model0")
    runs["model2_headset"] = CourseRun(
        "model2_headset",
        "course_headset",
        runs["model2"].config.replace(name="course_model2_headset", frame="headset"),
    )
    runs["mlp16"] = CourseRun("mlp16", "course", options=dict(MLP_OPTIONS))
    base = RunConfig.from_toml(config_dir / "beta_grid.toml")
    for setting, betas in ((0, BETAS + BETAS_BEYOND), (1, BETAS)):
        for beta in betas:
            name = _beta_name(setting, beta)
            c = base.replace(name=f"course_{name}", setting=setting, beta=beta)
            runs[name] = CourseRun(name, "beta", c)
    for s in range(5):
        c = RunConfig.from_toml(config_dir / f"real_model{s}.toml")
        runs[f"real_model{s}"] = CourseRun(
            f"real_model{s}", "bandai", c, decoder_from="real_model0" if s in (3, 4) else None
        )
    c = runs["real_model4"].config.replace(
        name="course_real_model4_matched_variance", objective="matched_variance", max_epochs=15
    )
    runs["real_model4_matched_variance"] = CourseRun(
        "real_model4_matched_variance", "bandai", c, decoder_from="real_model0"
    )
    runs["real_mlp16"] = CourseRun("real_mlp16", "bandai", options=dict(REAL_MLP_OPTIONS))
    runs["real_mean"] = CourseRun("real_mean", "bandai", options={"frame": "pelvis"}, baseline="mean")
    return runs


def package_runs() -> list[str]:
    """The runs shipped as package data (every run but the ``real_*`` ones), in training order."""
    return [name for name, run in course_runs().items() if not run.real]


def _out_dir(run: CourseRun, out_dir: str | Path | None) -> Path:
    return Path(out_dir) if out_dir is not None else real_models_dir() if run.real else weights_dir()


def _train_dir(root: Path, name: str) -> Path:
    return root / "course-train" / name


def _export(
    run: CourseRun, data: PreparedData, out_dir: Path, trained, wall_time: float, world: dict | None = None
) -> None:
    world = WORLDS[run.world] if world is None else world
    manifest = {
        "world": {**world, "name": run.world, "fingerprint": world_fingerprint(data)},
        "data_manifest_hash": data.manifest_hash,
        "code_version": code_version(),
        "wall_time_s": round(wall_time, 1),
        "torch_version": torch.__version__,
    }
    if run.kind == "vae":
        result: TrainResult = trained
        frozen = ("decoder.",) if run.decoder_from else ()
        state = half_precision(
            {k: v for k, v in result.model.state_dict().items() if not k.startswith(frozen)}
        )
        model = copy.deepcopy(result.model).eval()  # the model as it will be loaded: float16-rounded weights
        model.load_state_dict({**model.state_dict(), **state}, strict=True)
        if run.decoder_from:  # the frozen decoder as the decoder's own shipped file rounds it
            model.decoder.load_state_dict(half_precision(model.decoder.state_dict()), strict=True)
        config = run.config.replace(decoder_checkpoint="")
        manifest.update(
            config=config.to_dict(),
            epochs=len(result.history),
            history=[
                {
                    k: v
                    for k, v in h.items()
                    if k in ("epoch", "train_loss", "val_loss", "val_position_error", "seconds")
                }
                for h in result.history
            ],
            test_metrics=course_metrics(model, data),
            check_metrics=course_metrics(model, data, CHECK_STRIDE),
        )
        write_shipped(
            out_dir, run.name, "vae", state, manifest, config=config.to_dict(), decoder_from=run.decoder_from
        )
    else:
        baseline: Baseline = trained
        state = half_precision(baseline.state())
        loaded = baseline_from_state(state)
        manifest.update(
            options=run.options,
            epochs=len(getattr(baseline, "history_log", [])),
            history=getattr(baseline, "history_log", []),
            test_metrics=course_metrics(loaded, data),
            check_metrics=course_metrics(loaded, data, CHECK_STRIDE),
        )
        write_shipped(out_dir, run.name, run.kind, state, manifest, decoder_from=None)


def export_course(
    names: Sequence[str] | None = None,
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    on_done: Callable[[str, float], None] | None = None,
) -> list[str]:
    """Export finished training runs from ``<cache>/course-train`` again, without training (after a change of
    the shipped format or of the metrics). Baselines are not checkpointed: they are left out (train them).

    Unlike :func:`train_course` this loads each run's checkpoint as it is, without comparing the data
    manifest hash (code edits change it); the world is matched by its fingerprint as for any shipped model.
    """
    from hmdlib.training.checkpoint import load_checkpoint

    runs = course_runs()
    names = [n for n in (package_runs() if names is None else names) if runs[n].kind == "vae"]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    worlds: dict[str, PreparedData] = {}
    done = []
    for name in names:
        run = runs[name]
        path = _train_dir(root, name) / CHECKPOINT_NAME
        start = time.perf_counter()
        model, config, meta = load_checkpoint(path)
        if not meta.get("finished", False):
            raise ConfigError(
                f"course run {name!r}: {path} is not finished; train it with `hmd course train`"
            )
        if config.replace(decoder_checkpoint="").identity_hash() != run.config.identity_hash():
            raise ConfigError(
                f"course run {name!r}: {path} was trained with another config than the recipe's"
            )
        if run.world not in worlds:
            worlds[run.world] = course_world(run.world, cache_dir)
        history = meta["history"]
        result = TrainResult(model, config, history, meta["metrics"], path, len(history))
        wall = sum(h.get("seconds", 0.0) for h in history)
        _export(run, worlds[run.world], _out_dir(run, out_dir), result, wall)
        done.append(name)
        if on_done is not None:
            on_done(name, time.perf_counter() - start)
    return done


def train_course(
    names: Sequence[str] | None = None,
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    on_done: Callable[[str, float], None] | None = None,
    *,
    max_epochs: int | None = None,
    world_minutes: float | None = None,
) -> list[str]:
    """Train (or resume, or load) the runs ``names`` (default: all the package's, :func:`package_runs`; the
    ``real_*`` runs are trained when named, from ``../shared/data``) and export them to ``out_dir``
    (default: ``$HMD_COURSE_WEIGHTS`` or the package's ``weights`` folder; for the ``real_*`` runs
    :func:`real_models_dir`). Returns the names exported.

    ``max_epochs`` and ``world_minutes`` shrink the budget of every run (a quick rehearsal of the recipe:
    the same runs, architectures and objectives on a smaller world, for fewer epochs).

    A run that freezes model 0's decoder needs model 0 trained first: listed in the same call, it is
    ordered after it; otherwise model 0's training checkpoint must exist in the cache.
    ``on_done(name, seconds)`` is called after each export (the CLI prints it).
    """
    runs = course_runs()
    names = package_runs() if names is None else list(names)
    unknown = [n for n in names if n not in runs]
    if unknown:
        raise ConfigError(f"course runs {unknown} unknown; choose from {', '.join(runs)}")
    names = [n for n in runs if n in names]  # the recipe's order: model 0 first
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    worlds: dict[str, PreparedData] = {}
    for name in names:
        run = runs[name]
        world = dict(WORLDS[run.world])
        if world_minutes is not None and not run.real:
            world["minutes"] = float(world_minutes)
        if run.world not in worlds:
            worlds[run.world] = (
                course_world(run.world, cache_dir)
                if run.real
                else prepare_synthetic(**world, cache_dir=cache_dir)
            )
        data = worlds[run.world]
        start = time.perf_counter()
        if run.kind == "vae":
            config = run.config
            if max_epochs is not None:
                config = config.replace(max_epochs=max_epochs)
            if world_minutes is not None and not run.real:
                config = config.replace(data_minutes=world["minutes"])
            if run.decoder_from:
                decoder = _train_dir(root, run.decoder_from) / CHECKPOINT_NAME
                if not decoder.is_file():
                    raise ConfigError(
                        f"course run {name!r} freezes {run.decoder_from}'s decoder: train {run.decoder_from} "
                        f"first (no {decoder})"
                    )
                config = config.replace(decoder_checkpoint=str(decoder))
            trained = train_or_load(config, data, _train_dir(root, name), progress=progress)
            wall = sum(h.get("seconds", 0.0) for h in trained.history) or (time.perf_counter() - start)
        else:
            options = dict(run.options)
            if max_epochs is not None and run.baseline == "mlp":
                options["max_epochs"] = max_epochs
            trained = build_baseline(run.baseline, **options).fit(data.train, data.validation)
            wall = time.perf_counter() - start
        _export(
            replace(run, config=config) if run.kind == "vae" else run,
            data,
            _out_dir(run, out_dir),
            trained,
            wall,
            world,
        )
        if on_done is not None:
            on_done(name, time.perf_counter() - start)
    return names
