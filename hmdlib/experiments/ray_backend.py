"""The sweep on a Ray cluster (``run_sweep(..., backend="ray")``, ``hmd sweep --backend ray``).

Every planned run that is not already finished becomes one Ray task (:func:`_sweep_task`) with its resource
request: ``num_cpus = cpus_per_run`` (default: the torch threads per run) and, where the cluster has GPUs and
the run's device is not ``"cpu"``, ``num_gpus = 1``. A model 3/4 task takes its model-0 task's ``ObjectRef``
as an argument, so Ray starts it only once model 0 has returned (Ray's own dependency tracking; nothing polls).
The data are put into the object store once and every task receives the same reference.

Guarantees, the same as the local backend's:

* a finished run is skipped: in the driver when its record (and, for 3/4, its model 0) is finished, else in
  the task after its model 0 returns (:func:`hmdlib.experiments.sweep.finished_row`, the same check);
* a worker or node that dies costs only the runs it held: Ray re-runs the task (``max_retries``; user errors
  are *not* retried: ``retry_exceptions=False``, the task returns them as a failed outcome with the
  traceback) and the run continues from its last epoch checkpoint; a run whose worker dies on every try is
  reported failed with Ray's error, and its models 3/4 fail with it;
* the run folders hold the only state: checkpoints and ``metrics.json`` are written by the workers through
  :mod:`hmdlib.atomic_write` (temporary file in the same folder, fsync, ``os.replace``), the results table by
  the driver alone. On a cluster ``out_dir`` must be a POSIX file system that every node mounts at the same
  path, with atomic rename within a folder (NFSv3+/Lustre/CephFS/GPFS; not an object-store mount such as
  s3fs), and every node needs the same hmdlib and torch installed (docs/sweep.md).
"""

from __future__ import annotations

import os
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hmdlib.errors import ConfigError

__all__ = ["RayOptions", "ray_available", "connect", "run_on_ray"]

INSTALL_HINT = "the Ray backend needs Ray: pip install 'hmdlib[ray]' (or pip install ray)"


@dataclass(frozen=True)
class RayOptions:
    """How the Ray backend connects and what each run asks for.

    address: an existing cluster (``"auto"``, ``"10.0.0.1:6379"``, ``"ray://..."``); None starts a local
    cluster in this process (``ray.init(num_cpus=...)``) and shuts it down afterwards. A process already
    connected to Ray (``ray.is_initialized()``) keeps that connection either way.
    num_cpus: CPUs of the local cluster (None: ``workers * cpus_per_run``, so ``workers`` runs at once).
    cpus_per_run: ``num_cpus`` of each task (None: the torch threads per run).
    gpus_per_run: ``num_gpus`` of each task (None: 1 where the cluster has a GPU and the run's device is not
    ``"cpu"``, else 0; 0.5 puts two runs on one GPU).
    max_retries: how often Ray re-runs a task whose worker or node died (not on a Python exception).
    object_store_memory: bytes of the local cluster's object store (None: Ray's default, 30 % of memory).
    execute: the function a task runs, with :func:`~hmdlib.experiments.sweep.execute_run`'s signature
    (None: that function); tests wrap it to kill a worker or record the order.
    """

    address: str | None = None
    num_cpus: int | None = None
    cpus_per_run: float | None = None
    gpus_per_run: float | None = None
    max_retries: int = 3
    object_store_memory: int | None = None
    execute: Callable | None = None


def ray_available() -> bool:
    """True when ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(f"{INSTALL_HINT} ({exc})") from None
    return ray


def connect(options: RayOptions, workers: int = 1, num_threads: int = 1) -> bool:
    """Connect this process to Ray as ``options`` say; True when it started a local cluster (the caller
    then shuts it down with ``ray.shutdown()``), False when it joined one or was connected already."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    if options.address is not None:
        ray.init(address=options.address)
        return False
    cpus_per_run = options.cpus_per_run or num_threads
    num_cpus = options.num_cpus if options.num_cpus is not None else max(1, round(workers * cpus_per_run))
    ray.init(num_cpus=num_cpus, object_store_memory=options.object_store_memory, include_dashboard=False)
    return True


def _outcome(status: str, t0: float, **fields) -> dict[str, Any]:
    return {
        "status": status,
        "seconds": time.perf_counter() - t0,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        **fields,
    }


def _sweep_task(run, data, start_frame, num_threads, manifest_hash, execute, finished_row, parent=None):
    """One planned run in a Ray worker: the outcome as a dict (never raises for a run's own error).

    ``execute`` / ``finished_row``: :func:`~hmdlib.experiments.sweep.execute_run` and ``finished_row`` (passed
    in by the sweep, so that this module does not import it back); ``parent`` is the model-0 task's outcome
    (Ray resolves the ObjectRef before this starts), or None.
    """
    import torch

    t0 = time.perf_counter()
    torch.set_num_threads(num_threads)
    if parent is not None and parent["status"] == "failed":
        return _outcome("failed", t0, error=f"model 0 run {run.depends_on} failed")
    try:
        row = finished_row(run, manifest_hash, start_frame)
        if row is not None:
            return _outcome("skipped", t0, row=row)
        row = execute(run, data, start_frame)
    except Exception as exc:  # a user error: returned, not raised, so Ray does not retry it
        return _outcome("failed", t0, error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
    return _outcome("trained", t0, row=row)


def _gpus_per_run(ray, options: RayOptions, plan) -> float:
    if options.gpus_per_run is not None:
        if options.gpus_per_run < 0:
            raise ConfigError(f"--gpus-per-run: need >= 0, got {options.gpus_per_run}")
        return float(options.gpus_per_run)
    has_gpu = ray.cluster_resources().get("GPU", 0) >= 1
    return 1.0 if has_gpu and any(r.config.device != "cpu" for r in plan) else 0.0


def run_on_ray(
    plan: Sequence,
    data,
    start_frame: int,
    num_threads: int,
    options: RayOptions,
    settle: Callable,
    callback: Callable | None = None,
    workers: int = 1,
    *,
    execute_run: Callable,
    finished_row: Callable,
    outcome: type,
) -> None:
    """Run ``plan`` as Ray tasks; ``settle(run, outcome(...))`` is called in this process as each run ends
    (for a model 3/4 run always after its model 0). Runs whose record is already finished are settled as
    skipped without a task. Called by :func:`hmdlib.experiments.sweep.run_sweep`, which validated the plan and
    passes its ``execute_run``, ``finished_row`` and ``RunOutcome`` (this module does not import the sweep)."""
    execute = options.execute or execute_run

    ray = _import_ray()
    if options.max_retries < 0:
        raise ConfigError(f"--max-retries: need >= 0, got {options.max_retries}")
    if options.address is not None and workers != 1:
        raise ConfigError(
            "--workers: with --address the cluster's resources decide how many runs run at once "
            "(use --cpus-per-run / --gpus-per-run)"
        )
    cpus_per_run = options.cpus_per_run if options.cpus_per_run is not None else float(num_threads)
    if cpus_per_run <= 0:
        raise ConfigError(f"--cpus-per-run: need > 0, got {cpus_per_run}")
    manifest_hash = str(data.manifest_hash)

    # Skip in the driver what is finished already (a model 3/4 only when its model 0 is skipped too, since
    # a retrained model 0 changes the decoder it froze): a second identical sweep submits no task at all.
    todo = []
    skipped: set[str] = set()
    for run in plan:
        if run.depends_on is None or run.depends_on in skipped:
            row = finished_row(run, manifest_hash, start_frame)
            if row is not None:
                skipped.add(run.run_id)
                settle(run, outcome(run.run_id, "skipped", row=row))
                continue
        todo.append(run)
    if not todo:
        return

    started = connect(options, workers, num_threads)
    refs: dict[str, Any] = {}
    pending: dict[Any, tuple[Any, float]] = {}
    failed: set[str] = set()
    try:
        task = ray.remote(_sweep_task)
        gpus = _gpus_per_run(ray, options, todo)
        data_ref = ray.put(data)
        for run in todo:  # plan order: a model 0 is submitted before the 3/4 that take its ref
            parent = refs.get(run.depends_on) if run.depends_on else None
            use_gpu = gpus if run.config.device != "cpu" else 0.0
            ref = task.options(
                num_cpus=cpus_per_run,
                num_gpus=use_gpu,
                max_retries=options.max_retries,
                retry_exceptions=False,
                name=f"hmd-sweep:{run.run_id}",
            ).remote(run, data_ref, start_frame, num_threads, manifest_hash, execute, finished_row, parent)
            refs[run.run_id] = ref
            pending[ref] = (run, time.perf_counter())
            if callback is not None:
                callback("start", run, None)  # submitted: Ray starts it when resources (and model 0) allow
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                run, t0 = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as exc:  # the worker died on every try, or model 0's did
                    message = f"{type(exc).__name__}: {exc}"
                    if run.depends_on in failed:
                        message = f"model 0 run {run.depends_on} failed: {message}"
                    failed.add(run.run_id)
                    settle(run, outcome(run.run_id, "failed", None, message, time.perf_counter() - t0))
                    continue
                if out["status"] == "failed":
                    failed.add(run.run_id)
                settle(
                    run,
                    outcome(run.run_id, out["status"], out.get("row"), out.get("error"), out["seconds"]),
                )
    finally:
        for ref in pending:  # interrupted (Ctrl-C or an error here): do not leave tasks running
            ray.cancel(ref)
        if started:
            ray.shutdown()
