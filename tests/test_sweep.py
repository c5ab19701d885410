"""The sweep: grid expansion and order, subsets, bad input, a tiny end-to-end sweep, skipping finished runs."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import pytest

from hmdlib.cli import main
from hmdlib.errors import ConfigError
from hmdlib.experiments import (
    PRESETS,
    SweepGrid,
    base_config,
    expand_grid,
    read_results,
    read_rows,
    run_id,
    run_sweep,
)
from hmdlib.training import PAPER_GRID, RunConfig


def _index(plan):
    return {r.run_id: i for i, r in enumerate(plan)}


def test_paper_grid_has_150_runs_with_model0_before_its_3_and_4(tmp_path):
    plan = expand_grid(RunConfig(), PRESETS["paper"].grid, tmp_path)
    assert len(plan) == 150
    keys = {(r.config.setting, r.config.latent_dim, r.config.num_blocks, r.config.beta) for r in plan}
    assert len(keys) == 150
    assert Counter(r.config.setting for r in plan) == {m: 30 for m in range(5)}
    assert {r.config.latent_dim for r in plan} == set(PAPER_GRID["latent_dim"])
    assert {r.config.beta for r in plan} == set(PAPER_GRID["beta"])
    pos = _index(plan)
    for r in plan:
        c = r.config
        assert c.name == r.run_id == run_id(c.setting, c.latent_dim, c.num_blocks, c.beta)
        assert r.run_dir == (tmp_path / "runs" / r.run_id).resolve()
        if c.setting in (3, 4):
            parent = plan[pos[r.depends_on]]
            assert pos[r.depends_on] < pos[r.run_id]
            assert (parent.config.setting, parent.config.latent_dim, parent.config.num_blocks) == (
                0,
                c.latent_dim,
                c.num_blocks,
            )
            assert parent.config.beta == c.beta  # model 0 is trained per (d, n, beta)
            assert c.decoder_checkpoint == str(parent.checkpoint_path)
        else:
            assert r.depends_on is None and c.decoder_checkpoint == ""
    # each (d, n) block starts with its model-0 runs
    for start in range(0, 150, 25):
        assert [r.config.setting for r in plan[start : start + 5]] == [0] * 5
        assert len({(r.config.latent_dim, r.config.num_blocks) for r in plan[start : start + 25]}) == 1


def test_shared_model0_beta_gives_one_model0_per_depth_and_width(tmp_path):
    plan = expand_grid(RunConfig(), PRESETS["paper"].grid, tmp_path, model0_beta=0.01)
    assert len(plan) == 6 + 120
    pos = _index(plan)
    for r in plan:
        if r.config.setting in (3, 4):
            assert r.depends_on == run_id(0, r.config.latent_dim, r.config.num_blocks, 0.01)
            assert pos[r.depends_on] < pos[r.run_id]


def test_subset_selection(tmp_path):
    grid = PRESETS["paper"].grid.subset(models=[1, 2], latent_dims=[15], blocks=[3], betas=[0.1, 1])
    plan = expand_grid(RunConfig(), grid, tmp_path)
    assert [r.run_id for r in plan] == ["m1_d15_n3_b0.1", "m2_d15_n3_b0.1", "m1_d15_n3_b1", "m2_d15_n3_b1"]
    # a frozen-decoder model without model 0 in the selection still plans the model-0 runs it needs
    plan = expand_grid(RunConfig(), grid.subset(models=[4]), tmp_path)
    assert [r.run_id for r in plan] == ["m0_d15_n3_b0.1", "m0_d15_n3_b1", "m4_d15_n3_b0.1", "m4_d15_n3_b1"]


def test_cli_dry_run_lists_the_plan(tmp_path, capsys):
    assert main(["sweep", "--preset", "paper", "--dry-run", "--out", str(tmp_path)]) == 0
    assert "150 runs" in capsys.readouterr().out
    args = ["sweep", "--dry-run", "--models", "3", "--latent-dims", "15", "--blocks", "3", "--betas", "0.1"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[:2] == ["m0_d15_n3_b0.1", "m3_d15_n3_b0.1  (after m0_d15_n3_b0.1)"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"models": (1, 7)}, "unknown model id"),
        ({"models": ()}, "models is empty"),
        ({"betas": ()}, "betas is empty"),
        ({"latent_dims": (0,)}, "latent_dims"),
        ({"betas": (-1.0,)}, "betas"),
        ({"blocks": (3, 3)}, "repeats"),
    ],
)
def test_bad_grids_raise_config_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        SweepGrid(**kwargs)


def test_bad_sweep_input(tmp_path, capsys):
    with pytest.raises(ConfigError, match="empty grid"):
        run_sweep([], tmp_path)
    with pytest.raises(ConfigError, match="latent_dim"):
        base_config("reduced", overrides=["latent_dim=8"])
    with pytest.raises(ConfigError, match="unknown preset"):
        base_config("huge")
    with pytest.raises(ConfigError, match="workers"):
        run_sweep(
            expand_grid(
                RunConfig(), SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(1,)), tmp_path
            ),
            tmp_path,
            workers=0,
        )
    assert main(["sweep", "--dry-run", "--models", "1,9", "--out", str(tmp_path)]) == 2
    assert "unknown model id" in capsys.readouterr().err


# ---- a tiny sweep, end to end ----------------------------------------------------------------------------
TINY = {
    "data_source": "synthetic",
    "data_minutes": 2.0,  # the smallest synthetic set with validation and test windows
    "hidden_dim": 16,
    "sequence_channels": 8,
    "batch_size": 512,
    "max_epochs": 1,
    "patience": 0,
    "device": "cpu",
}


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """Models 0, 1, 3 at d = 4, n = 1, beta = 0.1, in 2 worker processes."""
    from hmdlib.data import prepare_synthetic

    root = tmp_path_factory.mktemp("sweep")
    cache = root / "cache"
    data = prepare_synthetic(TINY["data_minutes"], 0, "pelvis", cache_dir=cache)
    plan = expand_grid(
        base_config(None, overrides=TINY),
        SweepGrid(models=(0, 1, 3), latent_dims=(4,), blocks=(1,), betas=(0.1,)),
        root / "out",
    )
    events = []
    result = run_sweep(
        plan, root / "out", workers=2, data=data, callback=lambda e, r, o: events.append((e, r.run_id))
    )
    return {"root": root, "plan": plan, "data": data, "result": result, "events": events, "cache": cache}


def test_tiny_sweep_trains_evaluates_and_writes_the_table(tiny_sweep):
    result, plan, events = tiny_sweep["result"], tiny_sweep["plan"], tiny_sweep["events"]
    assert result.failed == {}
    assert result.ids("trained") == ["m0_d4_n1_b0.1", "m1_d4_n1_b0.1", "m3_d4_n1_b0.1"]
    # model 3 starts only after model 0 has finished
    assert events.index(("trained", "m0_d4_n1_b0.1")) < events.index(("start", "m3_d4_n1_b0.1"))
    for r in plan:
        assert r.checkpoint_path.is_file() and r.metrics_path.is_file()
    table = read_results(result.csv_path)
    assert list(table["run_id"]) == [r.run_id for r in plan]
    assert list(table["model"]) == [0, 1, 3]
    for col in (
        "latent_dim",
        "num_blocks",
        "beta",
        "config_hash",
        "position_error_cm",
        "legs_velocity_error_cm_s",
        "acceleration_cm_s2",
        "gt_acceleration_cm_s2",
        "hidden_dim",
        "max_epochs",
    ):
        assert col in table.columns
    assert (table["position_error_cm"] > 0).all() and (table["epochs"] == 1).all()
    assert table["gt_acceleration_cm_s2"].nunique() == 1  # the same test windows for every run
    rows = read_rows(result.json_path)
    assert [r["run_id"] for r in rows] == list(table["run_id"])
    assert rows[2]["depends_on"] == "m0_d4_n1_b0.1"
    assert {r["manifest_hash"] for r in rows} == {tiny_sweep["data"].manifest_hash}


def test_second_sweep_runs_nothing_and_a_broken_record_reruns_only_that_run(tiny_sweep):
    plan, data, out = tiny_sweep["plan"], tiny_sweep["data"], tiny_sweep["root"] / "out"
    again = run_sweep(plan, out, data=data)
    assert again.ids("trained") == [] and again.ids("skipped") == [r.run_id for r in plan]
    assert [r["position_error_cm"] for r in again.rows] == [
        r["position_error_cm"] for r in tiny_sweep["result"].rows
    ]
    record = json.loads(plan[1].metrics_path.read_text())
    record["config_hash"] = "0" * 64  # as if written by another config
    plan[1].metrics_path.write_text(json.dumps(record))
    third = run_sweep(plan, out, data=data)
    assert third.ids("trained") == ["m1_d4_n1_b0.1"]  # its finished checkpoint is loaded, not retrained
    assert third.ids("skipped") == ["m0_d4_n1_b0.1", "m3_d4_n1_b0.1"]


def test_table_accumulates_over_subsets(tiny_sweep, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(tiny_sweep["root"] / "out", out)
    plan = expand_grid(
        base_config(None, overrides=TINY),
        SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(0.1,)),
        out,
    )
    result = run_sweep(plan, out, data=tiny_sweep["data"])
    assert result.ids("skipped") == ["m1_d4_n1_b0.1"]
    assert [r["run_id"] for r in result.rows] == ["m0_d4_n1_b0.1", "m1_d4_n1_b0.1", "m3_d4_n1_b0.1"]


def test_figures_from_the_tiny_sweep(tiny_sweep, tmp_path):
    from hmdlib.plots.figures import figure4_qualitative, qualitative_inputs

    table = read_results(tiny_sweep["result"].json_path)
    gt, preds, info = qualitative_inputs(table, models=(1, 3), data=tiny_sweep["data"])
    assert gt.shape == (64, 22, 3) and sorted(preds) == ["model 1 (m1_d4_n1_b0.1)", "model 3 (m3_d4_n1_b0.1)"]
    assert all(p.shape == gt.shape for p in preds.values())
    assert 0 <= info["window"] < len(tiny_sweep["data"].test)
    other = dataclasses.replace(tiny_sweep["data"], manifest_hash="f" * 64)
    with pytest.raises(ConfigError, match="trained on other data"):
        qualitative_inputs(table, models=(1,), data=other)
    fig = figure4_qualitative(gt, preds)
    assert len(fig.axes) == 3 * 4 + 1  # ground truth + 2 models at 4 frames, and the colour bar
    out = tmp_path / "figs"
    # Fig. 4 through the CLI prepares the data again: covered above with the data passed in
    code = main(
        [
            "figures",
            "--results",
            str(tiny_sweep["result"].csv_path),
            "--out",
            str(out),
            "--models",
            "1,3",
            "--no-qualitative",
        ]
    )
    assert code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["sweep_fig5_position.png", "sweep_fig6_velocity.png", "sweep_fig7_acceleration.png"]
    assert all((out / n).stat().st_size > 1000 for n in names)


def test_backend_choice_errors(tmp_path, monkeypatch, capsys):
    import sys

    from hmdlib.experiments import RayOptions

    plan = expand_grid(
        RunConfig(), SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(1,)), tmp_path
    )
    with pytest.raises(ConfigError, match="unknown backend 'slurm'"):
        run_sweep(plan, tmp_path, backend="slurm")
    with pytest.raises(ConfigError, match="backend='ray'"):
        run_sweep(plan, tmp_path, ray_options=RayOptions())
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed: import ray fails
    with pytest.raises(ConfigError, match=r"pip install 'hmdlib\[ray\]'"):
        run_sweep(plan, tmp_path, backend="ray")
    assert main(["sweep", "--backend", "ray", "--models", "1", "--out", str(tmp_path)]) == 2
    assert "hmdlib[ray]" in capsys.readouterr().err
    assert main(["sweep", "--max-retries", "1", "--models", "1", "--out", str(tmp_path)]) == 2
    assert "--max-retries: only with --backend ray" in capsys.readouterr().err


# ---- audit: failures, bad input, run ids, moved folders ----------------------------------------------------
def test_a_run_that_fails_has_no_row_from_an_earlier_sweep(tiny_sweep, tmp_path, monkeypatch):
    import shutil

    import hmdlib.experiments.sweep as sweep

    out = tmp_path / "out"
    shutil.copytree(tiny_sweep["root"] / "out", out)
    # another definition of m1 (2 epochs) whose run fails: the 1-epoch row of the earlier sweep is not its result
    plan = expand_grid(
        base_config(None, overrides={**TINY, "max_epochs": 2}),
        SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(0.1,)),
        out,
    )

    def fail(run, data, start_frame=0, progress=False):
        raise RuntimeError(f"{run.run_id} broke")

    monkeypatch.setattr(sweep, "execute_run", fail)
    result = run_sweep(plan, out, data=tiny_sweep["data"])
    assert list(result.failed) == ["m1_d4_n1_b0.1"] and "broke" in result.failed["m1_d4_n1_b0.1"]
    assert [r["run_id"] for r in result.rows] == ["m0_d4_n1_b0.1", "m3_d4_n1_b0.1"]
    assert [r["run_id"] for r in read_rows(out / "results.json")] == ["m0_d4_n1_b0.1", "m3_d4_n1_b0.1"]


def test_skipped_rows_name_the_folder_the_run_is_in_now(tiny_sweep, tmp_path):
    import shutil

    out = tmp_path / "moved"
    shutil.copytree(tiny_sweep["root"] / "out", out)
    plan = expand_grid(
        base_config(None, overrides=TINY),
        SweepGrid(models=(0, 1), latent_dims=(4,), blocks=(1,), betas=(0.1,)),
        out,
    )
    result = run_sweep(plan, out, data=tiny_sweep["data"])
    assert result.ids("skipped") == [r.run_id for r in plan]
    by_id = {r["run_id"]: r for r in result.rows}
    for run in plan:
        assert by_id[run.run_id]["run_dir"] == str(run.run_dir)
        assert by_id[run.run_id]["checkpoint"] == str(run.checkpoint_path)


def test_an_out_dir_that_is_a_file_is_an_error_naming_out(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    grid = SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(1,))
    for out, message in ((afile, "is a file"), (afile / "sub", "cannot be the sweep folder")):
        plan = expand_grid(RunConfig(**TINY), grid, out)
        with pytest.raises(ConfigError, match=f"--out: .*{message}"):
            run_sweep(plan, out, data=object())  # before any data are touched or any run starts
    assert main(["sweep", "--models", "1", "--latent-dims", "4", "--blocks", "1", "--out", str(afile)]) == 2
    assert "--out:" in capsys.readouterr().err
    assert afile.read_text() == "not a folder"


def test_distinct_betas_get_distinct_run_ids(tmp_path):
    assert run_id(1, 15, 3, 1e-4) == "m1_d15_n3_b0.0001"  # the usual betas keep their :g names
    assert run_id(0, 15, 3, 5.0) == "m0_d15_n3_b5" and run_id(0, 15, 3, 0.01) == "m0_d15_n3_b0.01"
    grid = SweepGrid(models=(1,), latent_dims=(4,), blocks=(1,), betas=(0.1234567, 0.12345671))
    plan = expand_grid(RunConfig(), grid, tmp_path)
    assert len({r.run_id for r in plan}) == 2  # :g gave both "b0.123457"
    assert [r.config.beta for r in plan] == [0.1234567, 0.12345671]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"betas": ("0.1",)}, "betas"),
        ({"betas": (True,)}, "betas"),
        ({"models": (1.0,)}, "models"),
        ({"models": (True,)}, "models"),
        ({"latent_dims": (15.0,)}, "latent_dims"),
    ],
)
def test_grid_values_of_the_wrong_type_raise_config_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        SweepGrid(**kwargs)


def test_model0_beta_of_the_wrong_type(tmp_path):
    with pytest.raises(ConfigError, match="model0_beta"):
        expand_grid(RunConfig(), SweepGrid(models=(3,)), tmp_path, model0_beta="0.1")


def test_runs_with_other_augmentation_are_other_data(tmp_path):
    from hmdlib.experiments import PlannedRun

    real = RunConfig(setting=1, data_source="real", data_paths=("clips",), device="cpu")
    plan = [
        PlannedRun("a", real.replace(name="a"), tmp_path / "a"),
        PlannedRun("b", real.replace(name="b", augment=("mirror",)), tmp_path / "b"),
    ]
    with pytest.raises(ConfigError, match="data fields"):
        run_sweep(plan, tmp_path)


def test_a_config_file_sweep_has_its_own_default_folder(capsys):
    from tests.conftest import ROOT

    args = ["sweep", "--dry-run", "--models", "1", "--latent-dims", "15", "--blocks", "3", "--betas", "0.01"]
    assert main([*args, "--config", str(ROOT / "configs" / "model1.toml")]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "1 runs -> runs/sweep-model1"
    assert main(args) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "1 runs -> runs/sweep-reduced"


def test_a_killed_local_worker_fails_its_runs_and_the_sweep_goes_on(tiny_sweep, tmp_path):
    import multiprocessing
    import os
    import signal
    import time

    out = tmp_path / "out"
    plan = expand_grid(
        base_config(None, overrides=TINY),
        SweepGrid(models=(1, 2), latent_dims=(4,), blocks=(1,), betas=(0.1, 1.0)),
        out,
    )[:3]
    killed = []

    def kill_a_worker(event, run, outcome):  # as the out-of-memory killer would
        if event == "start" and not killed and multiprocessing.active_children():
            time.sleep(0.5)
            pid = multiprocessing.active_children()[0].pid
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    result = run_sweep(plan, out, workers=2, data=tiny_sweep["data"], callback=kill_a_worker)
    assert killed
    assert len(result.outcomes) == 3  # every run has an outcome: none dropped
    assert result.failed and all("terminated abruptly" in e for e in result.failed.values())
    assert result.ids("trained") == [plan[2].run_id]  # submitted after the crash, to a fresh pool
    assert [r["run_id"] for r in read_rows(out / "results.json")] == [plan[2].run_id]


def test_edited_evaluation_code_reevaluates_without_retraining(tiny_sweep, monkeypatch):
    # last user of the module fixture: it leaves records of the "edited" code behind
    import hmdlib.experiments.sweep as sweep

    plan, data, out = tiny_sweep["plan"], tiny_sweep["data"], tiny_sweep["root"] / "out"
    stamps = [r.checkpoint_path.stat().st_mtime_ns for r in plan]
    monkeypatch.setattr(sweep, "evaluation_fingerprint", lambda: {"hmdlib.models.predict": "edited"})
    result = run_sweep(plan, out, data=data)
    assert result.ids("trained") == [r.run_id for r in plan]
    assert [r.checkpoint_path.stat().st_mtime_ns for r in plan] == stamps  # loaded, not retrained
    assert run_sweep(plan, out, data=data).ids("skipped") == [r.run_id for r in plan]
