"""The sweep's Ray backend on a real local Ray cluster (2 CPUs): a small plan end to end with the same table as
the local backend, model 3 after its model 0, a worker killed mid-run and retried, failures reported with
their cause, a second sweep that submits nothing, and the command line.

The runs are tiny (2 minutes of synthetic data, hidden 16, 2 epochs) so the file runs in about a minute on
two slow cores; the cluster is started once for the module. Skipped when Ray is not installed
(``pip install 'hmdlib[ray]'``; ``scripts/dev.sh`` installs it).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

ray = pytest.importorskip(
    "ray", reason="ray is not installed: pip install 'hmdlib[ray]' (scripts/dev.sh installs it)"
)

from hmdlib.cli import main  # noqa: E402
from hmdlib.experiments import SweepGrid, base_config, expand_grid, run_sweep  # noqa: E402
from hmdlib.experiments.ray_backend import RayOptions, connect  # noqa: E402
from tests.test_sweep import TINY as LOCAL_TINY  # noqa: E402

# test_sweep's tiny runs, for two epochs, so that a worker can be killed between them
TINY = {**LOCAL_TINY, "lr": 0.003, "max_epochs": 2}
GRID = SweepGrid(models=(0, 1, 3), latent_dims=(4,), blocks=(1,), betas=(0.1,))
M0, M1, M3 = "m0_d4_n1_b0.1", "m1_d4_n1_b0.1", "m3_d4_n1_b0.1"
# columns that name the run's folder or time it: they differ between two sweeps into two folders
PLACE_AND_TIME = {"run_dir", "checkpoint", "decoder_checkpoint", "config_hash", "train_seconds"}


def _plan(out: Path):
    return expand_grid(base_config(None, overrides=TINY), GRID, out)


def instrumented(log_dir: Path, actions: dict[str, str]):
    """An ``execute`` for RayOptions: logs each attempt's start and end (time, pid) to ``log_dir/<run>.log``
    and, per run id, ``"kill_mid_run"`` (SIGKILL its own worker once the first epoch's checkpoint is on
    disk, on the first attempt only: the log file is the marker), ``"kill_always"`` or ``"raise"``.

    Defined as a closure so that Ray pickles it by value (the workers cannot import this test module).
    """
    log_dir = str(log_dir)

    def execute(run, data, start_frame=0):
        import os
        import signal
        import threading
        import time

        from hmdlib.experiments.sweep import execute_run

        log = os.path.join(log_dir, f"{run.run_id}.log")
        with open(log, "a") as fh:
            fh.write(f"start {time.time()} {os.getpid()}\n")
        with open(log) as fh:
            attempt = sum(line.startswith("start") for line in fh)
        action = actions.get(run.run_id)
        if action == "raise":
            raise ValueError(f"a user error in {run.run_id}")
        if action == "kill_always":
            os.kill(os.getpid(), signal.SIGKILL)
        if action == "kill_mid_run" and attempt == 1:

            def kill_after_first_epoch():
                while not run.checkpoint_path.exists():
                    time.sleep(0.005)
                os.kill(os.getpid(), signal.SIGKILL)

            threading.Thread(target=kill_after_first_epoch, daemon=True).start()
        row = execute_run(run, data, start_frame)
        with open(log, "a") as fh:
            fh.write(f"end {time.time()} {os.getpid()}\n")
        return row

    return execute


def _log(log_dir: Path, rid: str) -> list[tuple[str, float, int]]:
    path = log_dir / f"{rid}.log"
    if not path.exists():
        return []
    return [(k, float(t), int(p)) for k, t, p in (line.split() for line in path.read_text().splitlines())]


def _same_rows(rows, reference):
    assert [r["run_id"] for r in rows] == [r["run_id"] for r in reference]
    for row, ref in zip(rows, reference, strict=True):
        assert set(row) == set(ref)
        for key in set(ref) - PLACE_AND_TIME:
            a, b = row[key], ref[key]
            same = (
                isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
            ) or a == b
            assert same, f"{row['run_id']}.{key}: ray {a!r}, local {b!r}"


@pytest.fixture(scope="module")
def cluster():
    """A local 2-CPU Ray cluster, started by the backend's own connect() (the no-address path)."""
    assert not ray.is_initialized()
    assert connect(RayOptions(num_cpus=2, object_store_memory=200 * 2**20)) is True
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from hmdlib.data import prepare_synthetic

    cache = tmp_path_factory.mktemp("cache")
    full = prepare_synthetic(TINY["data_minutes"], 0, "pelvis", cache_dir=cache)
    # every 8th test window: the evaluation is most of a tiny run's cost; the same data for both backends
    return dataclasses.replace(full, test=full.test.subset(range(0, len(full.test), 8))), cache


@pytest.fixture(scope="module")
def local(tmp_path_factory, data):
    """The reference: the same plan on the local backend, in this process (one torch thread, conftest)."""
    out = tmp_path_factory.mktemp("local")
    result = run_sweep(_plan(out), out, data=data[0])
    assert result.failed == {} and result.ids("trained") == [M0, M1, M3]
    return result


@pytest.fixture(scope="module")
def ray_sweep(tmp_path_factory, cluster, data):
    out, logs = tmp_path_factory.mktemp("ray"), tmp_path_factory.mktemp("ray_logs")
    plan = _plan(out)
    events = []
    result = run_sweep(
        plan,
        out,
        data=data[0],
        backend="ray",
        ray_options=RayOptions(execute=instrumented(logs, {})),
        callback=lambda e, r, o: events.append((e, r.run_id)),
    )
    return {"out": out, "logs": logs, "plan": plan, "result": result, "events": events}


def test_ray_sweep_gives_the_local_backends_table(ray_sweep, local):
    result, plan = ray_sweep["result"], ray_sweep["plan"]
    assert result.failed == {}
    assert result.ids("trained") == [M0, M1, M3]
    _same_rows(result.rows, local.rows)  # same rows, same metrics, to the bit
    assert result.rows[2]["depends_on"] == M0
    for run in plan:
        assert run.checkpoint_path.is_file() and run.metrics_path.is_file()
        assert not list(run.run_dir.glob(".*.tmp"))  # the atomic writer left no temporary file
        assert len(_log(ray_sweep["logs"], run.run_id)) == 2  # one attempt: start, end
    assert sorted(e for e, _ in ray_sweep["events"]) == ["start"] * 3 + ["trained"] * 3


def test_model3_starts_after_its_model0_has_finished(ray_sweep):
    logs = ray_sweep["logs"]
    (_, _, _), (_, m0_end, _) = _log(logs, M0)
    (_, m3_start, _), _ = _log(logs, M3)
    assert m3_start >= m0_end
    events = ray_sweep["events"]
    assert events.index(("trained", M0)) < events.index(("trained", M3))


def test_a_second_ray_sweep_submits_nothing(ray_sweep, data):
    out, logs, plan = ray_sweep["out"], ray_sweep["logs"], ray_sweep["plan"]
    again = run_sweep(
        plan, out, data=data[0], backend="ray", ray_options=RayOptions(execute=instrumented(logs, {}))
    )
    assert again.ids("skipped") == [M0, M1, M3]
    assert all(len(_log(logs, rid)) == 2 for rid in (M0, M1, M3))  # no new attempt
    _same_rows(again.rows, ray_sweep["result"].rows)


def test_a_killed_worker_costs_only_its_run_which_is_retried(tmp_path, cluster, data, local):
    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    plan = _plan(out)
    result = run_sweep(
        plan,
        out,
        data=data[0],
        backend="ray",
        ray_options=RayOptions(max_retries=2, execute=instrumented(logs, {M0: "kill_mid_run"})),
    )
    assert result.failed == {}
    assert result.ids("trained") == [M0, M1, M3]
    m0 = _log(logs, M0)
    assert [k for k, _, _ in m0] == ["start", "start", "end"]  # killed after epoch 1, then retried
    assert m0[0][2] != m0[1][2]  # by a new worker process
    assert [k for k, _, _ in _log(logs, M1)] == ["start", "end"]  # the other run was not touched
    assert _log(logs, M3)[0][1] >= m0[2][1]  # model 3 waited for the retried model 0
    # the retry continued from the epoch-1 checkpoint (the generators' state is in it): same result
    _same_rows(result.rows, local.rows)


def test_runs_that_keep_failing_are_reported_with_their_cause(tmp_path, cluster, data):
    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    result = run_sweep(
        _plan(out),
        out,
        data=data[0],
        backend="ray",
        ray_options=RayOptions(max_retries=1, execute=instrumented(logs, {M0: "kill_always", M1: "raise"})),
    )
    assert sorted(result.failed) == [M0, M1, M3]  # none dropped
    assert len(_log(logs, M0)) == 2  # the first try and max_retries = 1 retry, then given up
    assert "died" in result.failed[M0] or "Crashed" in result.failed[M0], result.failed[M0]
    assert len(_log(logs, M1)) == 1  # a Python error is not retried
    assert "ValueError: a user error in m1_d4_n1_b0.1" in result.failed[M1]
    assert "Traceback" in result.failed[M1]
    assert result.failed[M3].startswith(f"model 0 run {M0} failed")
    assert _log(logs, M3) == []  # never started
    assert result.rows == []


def test_cli_ray_backend(ray_sweep, data, capsys):
    sets = [x for k, v in TINY.items() for x in ("--set", f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}")]
    args = ["sweep", *sets, "--models", "0,1,3", "--latent-dims", "4", "--blocks", "1", "--betas", "0.1"]
    args += ["--out", str(ray_sweep["out"]), "--cache-dir", str(data[1])]
    assert main([*args, "--backend", "ray"]) == 0  # this process is connected: it uses that cluster
    out = capsys.readouterr().out
    assert "0 trained, 3 skipped, 0 failed" in out
    assert main([*args, "--address", "auto"]) == 2
    assert "--address: only with --backend ray" in capsys.readouterr().err
    assert main([*args, "--backend", "ray", "--address", "auto", "--workers", "2"]) == 2
    assert "cluster's resources decide" in capsys.readouterr().err


def test_a_failed_ray_run_drops_the_row_an_earlier_sweep_left(ray_sweep, tmp_path, data):
    import shutil

    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    shutil.copytree(ray_sweep["out"], out)
    grid = SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(0.1,))
    plan = expand_grid(base_config(None, overrides={**TINY, "max_epochs": 3}), grid, out)  # another M1
    result = run_sweep(
        plan,
        out,
        data=data[0],
        backend="ray",
        ray_options=RayOptions(execute=instrumented(logs, {M1: "raise"})),
    )
    assert list(result.failed) == [M1]
    assert [r["run_id"] for r in result.rows] == [M0, M3]  # not the 2-epoch M1 of the earlier sweep
