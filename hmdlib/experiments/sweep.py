"""The paper's hyper-parameter sweep (Section 5.2): plan the grid, train and evaluate every run, skip finished ones.

The grid is ``d`` (``latent_dim``) x ``n`` (``num_blocks``) x ``beta`` x model (setting 0-4):

* **Model 0 is trained per setting** ``(d, n, beta)``, as in the paper: its decoder is what models 3 and 4
  of the same ``(d, n, beta)`` load and freeze, so the full grid is 3 x 2 x 5 settings x 5 models = 150
  runs. ``model0_beta`` (``hmd sweep --model0-beta``) instead trains one model 0 per ``(d, n)`` at that beta
  and shares its decoder across the betas of models 3 and 4 (6 + 120 = 126 runs for the full grid).
* Order: for each ``(d, n)``, its model-0 runs first, then models 1-4 for each beta. A selection of models
  that holds 3 or 4 but not 0 still plans the model-0 runs they need (as dependencies).
* Every run lives in ``<out>/runs/<run_id>/`` (``run_id`` like ``m1_d15_n3_b0.1``) and holds the training
  checkpoint (:mod:`hmdlib.training.checkpoint`) and ``metrics.json``: the config and its hash, the data's
  manifest hash, the decoder checkpoint's SHA-256 (3, 4) and the test metrics
  (:func:`hmdlib.evaluation.evaluate_poses` on the 64-frame test windows, posterior mean). A run counts as
  finished, and is skipped, when both files are valid and agree with the planned config, data and decoder
  (and the prediction and metric code is unchanged: otherwise the checkpoint is loaded and re-evaluated).

:func:`run_sweep` runs the plan in worker processes (``concurrent.futures.ProcessPoolExecutor``, spawn,
``torch.set_num_threads(1)`` per worker) and starts a model 3/4 run only once its model 0 has finished; with
``backend="ray"`` every run is a task on a Ray cluster instead (:mod:`hmdlib.experiments.ray_backend`).
"""

from __future__ import annotations

import json
import math
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hmdlib.atomic_write import atomic_write_json
from hmdlib.errors import CheckpointError, ConfigError
from hmdlib.experiments.ray_backend import INSTALL_HINT, RayOptions, ray_available, run_on_ray
from hmdlib.training.config import PAPER_GRID, RunConfig

__all__ = [
    "MODEL_IDS",
    "GRID_FIELDS",
    "METRICS_FILE",
    "SweepGrid",
    "SweepPreset",
    "PRESETS",
    "PlannedRun",
    "RunOutcome",
    "SweepResult",
    "run_id",
    "expand_grid",
    "base_config",
    "prepare_sweep_data",
    "finished_row",
    "execute_run",
    "evaluation_fingerprint",
    "run_sweep",
    "BACKENDS",
    "RayOptions",
]

MODEL_IDS = (0, 1, 2, 3, 4)
GRID_FIELDS = ("setting", "latent_dim", "num_blocks", "beta", "name", "decoder_checkpoint")
"""RunConfig fields the sweep sets per run; overriding them in the base config is an error."""
METRICS_FILE = "metrics.json"
RESULT_FORMAT = "hmdlib-sweep-run-v1"
BACKENDS = ("local", "ray")
"""``run_sweep(backend=...)`` / ``hmd sweep --backend``: a local process pool, or tasks on a Ray cluster."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class SweepGrid:
    """The values to sweep: ``models`` (settings 0-4), ``latent_dims`` d, ``blocks`` n, ``betas``.

    Raises ConfigError on an empty axis, an unknown model id, or a non-positive d / negative n or beta.
    """

    models: tuple[int, ...] = MODEL_IDS
    latent_dims: tuple[int, ...] = tuple(PAPER_GRID["latent_dim"])
    blocks: tuple[int, ...] = tuple(PAPER_GRID["num_blocks"])
    betas: tuple[float, ...] = tuple(float(b) for b in PAPER_GRID["beta"])

    def __post_init__(self):
        for name in ("models", "latent_dims", "blocks", "betas"):
            values = tuple(getattr(self, name))
            if not values:
                raise ConfigError(f"sweep grid: {name} is empty; the grid has no runs")
            if len(set(values)) != len(values):
                raise ConfigError(f"sweep grid: {name} = {list(values)} repeats a value")
            object.__setattr__(self, name, values)
        if any(isinstance(m, bool) or not isinstance(m, int) for m in self.models):
            raise ConfigError(f"sweep grid: models = {list(self.models)}: need integers in {list(MODEL_IDS)}")
        unknown = [m for m in self.models if m not in MODEL_IDS]
        if unknown:
            raise ConfigError(f"sweep grid: unknown model id(s) {unknown}; models are {list(MODEL_IDS)}")
        if any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in self.latent_dims):
            raise ConfigError(f"sweep grid: latent_dims = {list(self.latent_dims)}: need integers >= 1")
        if any(isinstance(n, bool) or not isinstance(n, int) or n < 0 for n in self.blocks):
            raise ConfigError(f"sweep grid: blocks = {list(self.blocks)}: need integers >= 0")
        if any(not _is_number(b) or not math.isfinite(b) or b < 0 for b in self.betas):
            raise ConfigError(f"sweep grid: betas = {list(self.betas)}: need finite numbers >= 0")
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))

    def subset(
        self,
        models: Iterable[int] | None = None,
        latent_dims: Iterable[int] | None = None,
        blocks: Iterable[int] | None = None,
        betas: Iterable[float] | None = None,
    ) -> SweepGrid:
        """A grid with some axes replaced (``None`` keeps the axis)."""
        return SweepGrid(
            tuple(self.models if models is None else models),
            tuple(self.latent_dims if latent_dims is None else latent_dims),
            tuple(self.blocks if blocks is None else blocks),
            tuple(self.betas if betas is None else betas),
        )


@dataclass(frozen=True)
class SweepPreset:
    """A named grid and the base config its runs start from (``overrides`` of the RunConfig defaults)."""

    name: str
    grid: SweepGrid
    overrides: dict[str, Any]
    description: str


PRESETS: dict[str, SweepPreset] = {
    "paper": SweepPreset(
        "paper",
        SweepGrid(),
        {},
        "Section 5.2's grid (150 runs) with the RunConfig defaults (= configs/model*.toml): 30 minutes of "
        "synthetic data, hidden 256, up to 100 epochs with patience 10",
    ),
    "reduced": SweepPreset(
        "reduced",
        SweepGrid(models=MODEL_IDS, latent_dims=(15, 30), blocks=(3, 6), betas=(0.01, 1.0)),
        {
            "data_source": "synthetic",
            "data_minutes": 6.0,
            "hidden_dim": 64,
            "sequence_channels": 32,
            "batch_size": 32,
            "lr": 3e-3,
            "max_epochs": 6,
            "patience": 0,
            "device": "cpu",
        },
        "40 runs (d in {15, 30}, n in {3, 6}, beta in {0.01, 1}, models 0-4) of small models "
        "(hidden 64) on 6 minutes of synthetic data, 6 epochs each: measured in docs/sweep.md",
    ),
}
"""``hmd sweep --preset``: ``paper`` (the full grid) and ``reduced`` (measured in docs/sweep.md)."""


@dataclass(frozen=True)
class PlannedRun:
    """One run of the sweep: its id, full config, folder, and the model-0 run it needs (3, 4) or None."""

    run_id: str
    config: RunConfig
    run_dir: Path
    depends_on: str | None = None

    @property
    def checkpoint_path(self) -> Path:
        from hmdlib.training.loop import CHECKPOINT_NAME

        return self.run_dir / CHECKPOINT_NAME

    @property
    def metrics_path(self) -> Path:
        return self.run_dir / METRICS_FILE


@dataclass
class RunOutcome:
    """What happened to one planned run: ``status`` in {"trained", "skipped", "failed"}."""

    run_id: str
    status: str
    row: dict[str, Any] | None = None
    error: str | None = None
    seconds: float = 0.0


@dataclass
class SweepResult:
    """Outcomes in plan order, and the results table (rows and the files it was written to)."""

    outcomes: list[RunOutcome]
    rows: list[dict[str, Any]]
    csv_path: Path | None = None
    json_path: Path | None = None
    seconds: float = 0.0

    def ids(self, status: str) -> list[str]:
        """Run ids with the given status ("trained", "skipped", "failed")."""
        return [o.run_id for o in self.outcomes if o.status == status]

    @property
    def failed(self) -> dict[str, str]:
        return {o.run_id: o.error or "" for o in self.outcomes if o.status == "failed"}


# ---- planning ------------------------------------------------------------------------------------------
def _beta_tag(beta: float) -> str:
    tag = format(float(beta), "g")  # 6 significant digits: exact for the usual betas, else the full repr
    return tag if float(tag) == float(beta) else repr(float(beta))


def run_id(setting: int, latent_dim: int, num_blocks: int, beta: float) -> str:
    """The folder name of a run: ``m{setting}_d{d}_n{n}_b{beta:g}``, e.g. ``m3_d15_n6_b0.0001`` (a beta that
    ``:g`` would round, such as 0.12345671, is written in full, so that distinct betas get distinct ids)."""
    return f"m{setting}_d{latent_dim}_n{num_blocks}_b{_beta_tag(beta)}"


def base_config(
    preset: str | None = "reduced",
    config_path: str | Path | None = None,
    overrides: Sequence[str] | dict[str, Any] = (),
) -> RunConfig:
    """The config every run starts from: the preset's base (or, with ``config_path``, that TOML file
    instead), then ``overrides`` (``key=value`` strings in TOML syntax, or a dict).

    Raises ConfigError for an unknown preset or an override of a field the grid sets (:data:`GRID_FIELDS`).
    """
    if config_path is not None:
        config = RunConfig.from_toml(config_path)
    elif preset is None:
        config = RunConfig()
    else:
        if preset not in PRESETS:
            raise ConfigError(f"--preset: unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        config = RunConfig().with_overrides(PRESETS[preset].overrides, origin=f"preset {preset!r}")
    if overrides:
        from hmdlib.training.config import parse_override

        values = dict(overrides) if isinstance(overrides, dict) else dict(map(parse_override, overrides))
        clash = sorted(set(values) & set(GRID_FIELDS))
        if clash:
            raise ConfigError(
                f"--set {clash}: the sweep sets these per run; use --models/--latent-dims/--blocks/--betas"
            )
        config = config.with_overrides(values)
    return config


def expand_grid(
    base: RunConfig, grid: SweepGrid, out_dir: str | Path, model0_beta: float | None = None
) -> list[PlannedRun]:
    """The runs of ``grid`` on top of ``base``, in execution order (model 0 before the 3/4 that need it).

    base: the shared config (its grid fields are replaced per run); out_dir: the sweep folder (runs go to
    ``out_dir/runs/<run_id>``; model 3/4 configs name model 0's checkpoint by its absolute path).
    model0_beta: None trains model 0 per (d, n, beta); a number trains one model 0 per (d, n) at that beta.
    Returns ``len(d) * len(n) * (len(beta) * #models)`` runs for the full model list (150 for the paper).
    """
    runs_root = Path(out_dir).resolve() / "runs"
    if model0_beta is not None and (
        not _is_number(model0_beta) or not math.isfinite(model0_beta) or model0_beta < 0
    ):
        raise ConfigError(f"model0_beta = {model0_beta!r}: need a finite number >= 0")
    frozen = [m for m in grid.models if m in (3, 4)]
    plan: list[PlannedRun] = []

    def make(setting: int, d: int, n: int, beta: float, depends_on: PlannedRun | None) -> PlannedRun:
        rid = run_id(setting, d, n, beta)
        config = base.replace(
            setting=setting,
            latent_dim=d,
            num_blocks=n,
            beta=float(beta),
            name=rid,
            decoder_checkpoint=str(depends_on.checkpoint_path) if depends_on is not None else "",
        )
        return PlannedRun(rid, config, runs_root / rid, depends_on.run_id if depends_on else None)

    for d in grid.latent_dims:
        for n in grid.blocks:
            model0: dict[float, PlannedRun] = {}
            if 0 in grid.models or frozen:
                betas0 = grid.betas if model0_beta is None else (float(model0_beta),)
                for b in betas0:
                    model0[b] = make(0, d, n, b, None)
                    plan.append(model0[b])
            for b in grid.betas:
                for m in grid.models:
                    if m == 0:
                        continue
                    parent = None
                    if m in (3, 4):
                        parent = model0[b if model0_beta is None else float(model0_beta)]
                    plan.append(make(m, d, n, b, parent))
    return plan


# ---- data -----------------------------------------------------------------------------------------------
def prepare_sweep_data(config: RunConfig, cache_dir: str | Path | None = None, progress: bool = False):
    """The ``PreparedData`` a config names (synthetic or real), through PRE's cache."""
    from hmdlib.data.datasets import prepare_real, prepare_synthetic

    if config.data_source == "synthetic":
        return prepare_synthetic(
            config.data_minutes, config.data_seed, config.frame, cache_dir=cache_dir, progress=progress
        )
    return prepare_real(
        list(config.data_paths),
        frame=config.frame,
        cache_dir=cache_dir,
        progress=progress,
        augment=config.augment,
    )


# ---- finished runs ---------------------------------------------------------------------------------------
EVALUATION_MODULES = ("hmdlib.models.predict", "hmdlib.evaluation.metrics")
"""Source files whose hash a run's ``metrics.json`` records: editing them re-evaluates (not retrains) it."""


def evaluation_fingerprint() -> dict[str, str]:
    """SHA-256 prefixes of the :data:`EVALUATION_MODULES` sources (``hmdlib.data.cache.code_fingerprint``)."""
    from hmdlib.data.cache import code_fingerprint

    return code_fingerprint(EVALUATION_MODULES)


def _decoder_sha(run: PlannedRun) -> str:
    from hmdlib.training.checkpoint import file_sha256

    if not run.config.has_frozen_decoder:
        return ""
    path = Path(run.config.decoder_checkpoint)
    return file_sha256(path) if path.is_file() else ""


def finished_row(run: PlannedRun, manifest_hash: str, start_frame: int = 0) -> dict[str, Any] | None:
    """The results row of ``run`` if it is finished, else None.

    Finished: ``metrics.json`` parses and records this config hash, data manifest hash, decoder SHA-256,
    ``start_frame`` and :func:`evaluation_fingerprint`; the checkpoint is a finished hmdlib checkpoint of the same config, data and decoder.
    """
    from hmdlib.training.checkpoint import read_checkpoint

    try:
        record = json.loads(run.metrics_path.read_text())
    except (OSError, ValueError):
        return None
    expected = {
        "format": RESULT_FORMAT,
        "config_hash": run.config.identity_hash(),
        "manifest_hash": str(manifest_hash),
        "decoder_checkpoint_sha256": _decoder_sha(run),
        "start_frame": int(start_frame),
        "evaluation_code": evaluation_fingerprint(),
    }
    if not isinstance(record, dict) or any(record.get(k) != v for k, v in expected.items()):
        return None
    try:
        payload = read_checkpoint(run.checkpoint_path)
    except CheckpointError:
        return None
    if not (
        payload.get("finished")
        and payload["config_hash"] == expected["config_hash"]
        and payload["manifest_hash"] == expected["manifest_hash"]
        and payload.get("decoder_checkpoint_sha256", "") == expected["decoder_checkpoint_sha256"]
    ):
        return None
    row = record.get("row")
    if not isinstance(row, dict):
        return None
    # the folder may have been moved or copied since: the row names where the run is now
    return {**row, "run_dir": str(run.run_dir), "checkpoint": str(run.checkpoint_path)}


# ---- one run ---------------------------------------------------------------------------------------------
def _row(
    run: PlannedRun, result, metrics: dict[str, float], train_seconds: float, manifest_hash: str
) -> dict[str, Any]:
    from hmdlib.training.config import RUNTIME_FIELDS

    cfg = run.config.to_dict()
    row: dict[str, Any] = {"run_id": run.run_id, "model": run.config.setting}
    for k, v in cfg.items():
        if k in RUNTIME_FIELDS:
            continue
        row[k] = ";".join(v) if isinstance(v, list) else v
    best = result.metrics
    row.update(
        {
            "config_hash": run.config.identity_hash(),
            "manifest_hash": manifest_hash,
            "run_dir": str(run.run_dir),
            "checkpoint": str(run.checkpoint_path),
            "depends_on": run.depends_on or "",
            "epochs": len(result.history),
            "best_epoch": int(best.get("epoch", 0)) if best else 0,
            "stopped_early": bool(result.stopped_early),
            "train_seconds": float(train_seconds),
            "val_loss": float(best.get("loss", math.nan)) if best else math.nan,
            "val_kl": float(best.get("kl", math.nan)) if best else math.nan,
        }
    )
    row.update({k: float(v) for k, v in metrics.items()})
    return row


def execute_run(run: PlannedRun, data, start_frame: int = 0, progress: bool = False) -> dict[str, Any]:
    """Train ``run`` (continuing or loading its checkpoint when it matches), evaluate it on ``data.test``
    with the posterior mean (:func:`hmdlib.models.predict`, :func:`hmdlib.evaluation.evaluate_poses` from
    ``start_frame``), write ``metrics.json`` atomically and return the results row.
    """
    import torch

    from hmdlib.evaluation.metrics import evaluate_poses
    from hmdlib.models.predict import predict
    from hmdlib.training.loop import train_or_load

    if len(data.test) == 0:
        raise ConfigError(
            f"{run.run_id}: the data have no test windows (data_minutes = {run.config.data_minutes}); "
            "use more data"
        )
    t0 = time.perf_counter()
    result = train_or_load(run.config, data, run.run_dir, progress=progress)
    train_seconds = time.perf_counter() - t0
    predicted = predict(result.model.cpu(), data.test, mode="mean")
    target = torch.cat([b.global_poses for b in data.test.iterate(256, shuffle=False)])
    metrics = evaluate_poses(predicted, target, fps=float(data.test.fps), start_frame=start_frame)
    row = _row(run, result, metrics, train_seconds, str(data.manifest_hash))
    atomic_write_json(
        run.metrics_path,
        {
            "format": RESULT_FORMAT,
            "run_id": run.run_id,
            "config": run.config.to_dict(),
            "config_hash": run.config.identity_hash(),
            "manifest_hash": str(data.manifest_hash),
            "decoder_checkpoint_sha256": _decoder_sha(run),
            "start_frame": int(start_frame),
            "evaluation_code": evaluation_fingerprint(),
            "evaluation": {"split": "test", "windows": len(data.test), "length": data.test.length},
            "row": row,
        },
    )
    return row


# worker-process state: the data, sent once per worker by the pool's initializer
_WORKER: dict[str, Any] = {}


def _init_worker(data, num_threads: int) -> None:
    import torch

    torch.set_num_threads(num_threads)
    _WORKER["data"] = data


def _run_in_worker(run: PlannedRun, start_frame: int) -> dict[str, Any]:
    try:
        return execute_run(run, _WORKER["data"], start_frame)
    except Exception as exc:  # send a picklable, readable error back
        raise RuntimeError(f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}") from None


# ---- the sweep -------------------------------------------------------------------------------------------
EventCallback = Callable[[str, PlannedRun, RunOutcome | None], None]


def run_sweep(
    plan: Sequence[PlannedRun],
    out_dir: str | Path,
    workers: int = 1,
    data=None,
    cache_dir: str | Path | None = None,
    start_frame: int = 0,
    callback: EventCallback | None = None,
    progress: bool = False,
    num_threads: int = 1,
    backend: str = "local",
    ray_options: RayOptions | None = None,
) -> SweepResult:
    """Run ``plan`` (from :func:`expand_grid`): skip finished runs, train and evaluate the others, and write
    the results table ``out_dir/results.csv`` and ``out_dir/results.json`` (:mod:`hmdlib.experiments.results`;
    rewritten after every trained run, and merged with the rows of other runs already in the table).

    workers: 1 runs in this process (threads untouched); N > 1 uses N spawned worker processes with
    ``torch.set_num_threads(num_threads)``. A run of model 3/4 starts once its model 0 is finished; if that
    fails, the run fails too. Failures do not stop the sweep; they are reported in the result.
    data: the ``PreparedData`` of the runs (default: prepared from the first run's config, cached in
    ``cache_dir``); all runs of a plan share the data fields of their base config.
    callback: ``callback(event, run, outcome)`` with event "start" (outcome None), "trained", "skipped" or
    "failed", called in this process as runs progress.
    progress: a tqdm bar over the runs on stderr.
    backend: ``"local"`` (this process or a ``ProcessPoolExecutor``, as above) or ``"ray"``: every run a Ray
    task (:mod:`hmdlib.experiments.ray_backend`; ``ray_options`` the :class:`RayOptions`: cluster address, resources
    per run, retries). With Ray and no address, ``workers`` runs go at once on a local cluster started here;
    the callback's "start" is then the submission. The table is the same as the local backend's.
    Raises ConfigError for an empty plan, duplicate run ids, runs with different data, ``workers < 1``, an
    unknown backend, ``backend="ray"`` without Ray installed, or an ``out_dir`` that cannot be a folder.
    A run that fails has no row in the table (a row an earlier sweep left for its id is dropped).
    """
    from hmdlib.experiments.results import merge_rows, write_results

    t_start = time.perf_counter()
    plan = list(plan)
    if not plan:
        raise ConfigError("sweep: the plan has no runs (empty grid)")
    if workers < 1:
        raise ConfigError(f"--workers: need >= 1, got {workers}")
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if backend == "ray" and not ray_available():
        raise ConfigError(INSTALL_HINT)
    if backend != "ray" and ray_options is not None:
        raise ConfigError("sweep: Ray options given for the local backend; pass backend='ray'")
    ids = [r.run_id for r in plan]
    if len(set(ids)) != len(ids):
        raise ConfigError("sweep: the plan repeats run ids")
    data_fields = ("data_source", "data_minutes", "data_seed", "data_paths", "augment", "frame")
    specs = {tuple(getattr(r.config, f) for f in data_fields) for r in plan}
    if len(specs) != 1:
        raise ConfigError(f"sweep: runs differ in their data fields {data_fields}; use one sweep per dataset")
    by_id = {r.run_id: r for r in plan}
    missing = sorted({r.depends_on for r in plan if r.depends_on and r.depends_on not in by_id})
    if missing:
        raise ConfigError(f"sweep: runs depend on model-0 runs missing from the plan: {missing}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out: {out_dir} is a file, not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file, or a file above it
        raise ConfigError(f"--out: {out_dir} cannot be the sweep folder ({exc.strerror or exc})") from None
    if data is None:
        data = prepare_sweep_data(plan[0].config, cache_dir)
    outcomes: dict[str, RunOutcome] = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(plan), desc="sweep", unit="run")

    def write_table() -> tuple[Path, Path, list[dict[str, Any]]]:
        new_rows = [outcomes[r.run_id].row for r in plan if r.run_id in outcomes and outcomes[r.run_id].row]
        # a run that failed in this sweep has no result: not the row an earlier sweep left in the table
        failed = {rid for rid, o in outcomes.items() if o.status == "failed"}
        rows = [r for r in merge_rows(out_dir / "results.json", new_rows) if r.get("run_id") not in failed]
        return (*write_results(rows, out_dir / "results.csv", out_dir / "results.json"), rows)

    def settle(run: PlannedRun, outcome: RunOutcome) -> None:
        outcomes[run.run_id] = outcome
        if outcome.status == "trained":  # keep the table current: an interrupted sweep keeps its rows
            write_table()
        if bar is not None:
            bar.update(1)
        if callback is not None:
            callback(outcome.status, run, outcome)

    try:
        if backend == "ray":
            run_on_ray(
                plan,
                data,
                start_frame,
                num_threads,
                ray_options or RayOptions(),
                settle,
                callback,
                workers,
                execute_run=execute_run,
                finished_row=finished_row,
                outcome=RunOutcome,
            )
        else:
            _run_local(plan, data, start_frame, workers, num_threads, outcomes, settle, callback)
    finally:
        if bar is not None:
            bar.close()

    ordered = [outcomes[r.run_id] for r in plan]
    csv_path, json_path, rows = write_table()
    return SweepResult(ordered, rows, csv_path, json_path, time.perf_counter() - t_start)


def _run_local(
    plan: list[PlannedRun],
    data,
    start_frame: int,
    workers: int,
    num_threads: int,
    outcomes: dict[str, RunOutcome],
    settle: Callable[[PlannedRun, RunOutcome], None],
    callback: EventCallback | None,
) -> None:
    """The local backend: runs in this process (``workers = 1``) or in a spawned process pool."""

    def ready(run: PlannedRun) -> bool | None:
        """True: can start; False: wait for model 0; None: model 0 failed."""
        if run.depends_on is None:
            return True
        parent = outcomes.get(run.depends_on)
        if parent is None:
            return False
        return None if parent.status == "failed" else True

    def new_pool() -> ProcessPoolExecutor:
        import multiprocessing

        return ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(data, num_threads),
        )

    pending = list(plan)
    running: dict[Future, tuple[PlannedRun, float]] = {}
    pool = new_pool() if workers > 1 else None
    try:
        while pending or running:
            started_any = False
            for run in list(pending):
                state = ready(run)
                if state is False:
                    continue
                if state is None:
                    pending.remove(run)
                    settle(
                        run, RunOutcome(run.run_id, "failed", error=f"model 0 run {run.depends_on} failed")
                    )
                    started_any = True
                    continue
                row = finished_row(run, data.manifest_hash, start_frame)
                if row is not None:
                    pending.remove(run)
                    settle(run, RunOutcome(run.run_id, "skipped", row=row))
                    started_any = True
                    continue
                if pool is not None and len(running) >= workers:
                    break
                pending.remove(run)
                started_any = True
                if callback is not None:
                    callback("start", run, None)
                t0 = time.perf_counter()
                if pool is None:
                    try:
                        row = execute_run(run, data, start_frame)
                        settle(run, RunOutcome(run.run_id, "trained", row, None, time.perf_counter() - t0))
                    except Exception as exc:
                        msg = f"{type(exc).__name__}: {exc}"
                        settle(run, RunOutcome(run.run_id, "failed", None, msg, time.perf_counter() - t0))
                    break  # re-scan: dependents may be ready now
                try:
                    future = pool.submit(_run_in_worker, run, start_frame)
                except BrokenProcessPool:
                    # a worker died (killed, out of memory): the runs it took down are settled as failed
                    # below; the rest of the plan goes on in a fresh pool
                    pool.shutdown(wait=True)
                    pool = new_pool()
                    future = pool.submit(_run_in_worker, run, start_frame)
                running[future] = (run, t0)
            if running and (not started_any or len(running) >= workers or not pending):
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    run, t0 = running.pop(fut)
                    seconds = time.perf_counter() - t0
                    try:
                        settle(run, RunOutcome(run.run_id, "trained", fut.result(), None, seconds))
                    except Exception as exc:
                        settle(run, RunOutcome(run.run_id, "failed", None, str(exc), seconds))
            elif not running and not started_any and pending:  # unreachable with a valid plan
                raise ConfigError(f"sweep: cannot schedule {[r.run_id for r in pending]}")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
