"""Figs. 4-7 from a synthetic results table: the Figures' axes and artists, and bad input."""

from __future__ import annotations

import itertools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from hmdlib.errors import ConfigError
from hmdlib.experiments.results import read_results, write_results
from hmdlib.plots.figures import (
    figure4_qualitative,
    figure5_position_errors,
    figure6_velocity_errors,
    figure7_accelerations,
    select_runs,
)

GT_ACC = 321.0


@pytest.fixture
def table():
    rng = np.random.default_rng(0)
    rows = []
    for m, d, n, b in itertools.product(range(5), (15, 30), (3, 6), (0.01, 1.0)):
        pos = 5.0 + m + 2 * b + rng.uniform(0, 1)  # model m is worse by m cm: a pattern the plot must show
        rows.append(
            {
                "run_id": f"m{m}_d{d}_n{n}_b{b:g}",
                "model": m,
                "latent_dim": d,
                "num_blocks": n,
                "beta": b,
                "position_error_cm": pos,
                "legs_position_error_cm": pos + 1,
                "velocity_error_cm_s": 10 * pos,
                "legs_velocity_error_cm_s": 10 * pos + 5,
                "acceleration_cm_s2": 200.0 + 10 * m,
                "legs_acceleration_cm_s2": 250.0 + 10 * m,
                "gt_acceleration_cm_s2": GT_ACC,
                "legs_gt_acceleration_cm_s2": GT_ACC + 50,
            }
        )
    return pd.DataFrame(rows)


def _legend_texts(fig):
    return [t.get_text() for leg in fig.legends for t in leg.get_texts()]


@pytest.mark.parametrize(
    "fn, column",
    [(figure5_position_errors, "position_error_cm"), (figure6_velocity_errors, "velocity_error_cm_s")],
)
def test_error_figures_facet_region_by_factor(table, fn, column):
    fig = fn(table)
    axes = np.array(fig.axes).reshape(2, 3)
    assert _legend_texts(fig) == ["model 1", "model 2", "model 3", "model 4"]
    assert [ax.get_xlabel() for ax in axes[1]] == [r"$\beta$", "latent dimension $d$", "residual blocks $n$"]
    assert [t.get_text() for t in axes[0, 0].get_xticklabels()] == ["0.01", "1"]
    assert [t.get_text() for t in axes[0, 1].get_xticklabels()] == ["15", "30"]
    assert "full body" in axes[0, 0].get_ylabel() and "legs" in axes[1, 0].get_ylabel()
    # the mean of each model over the runs with beta = 0.01 is drawn as a point of that model's line
    data_lines = [ln for ln in axes[0, 0].get_lines() if len(ln.get_xdata()) == 2]
    heights = sorted(float(np.asarray(ln.get_ydata())[0]) for ln in data_lines)
    sub = table[(table.model > 0) & (table.beta == 0.01)]
    expected = sorted(sub.groupby("model")[column].mean())
    np.testing.assert_allclose(heights, expected, rtol=1e-9)
    plt.close(fig)


def test_acceleration_figure_has_bars_and_the_ground_truth_line(table):
    fig = figure7_accelerations(table)
    assert len(fig.axes) == 2
    for ax, gt in zip(fig.axes, (GT_ACC, GT_ACC + 50), strict=True):
        ref = [ln for ln in ax.get_lines() if ln.get_label() == "ground truth"]
        assert len(ref) == 1 and np.allclose(ref[0].get_ydata(), gt)
        bars = [p for p in ax.patches if p.get_height() > 0]
        assert len(bars) == 4 * 2  # models 1-4 x two betas
        assert [t.get_text() for t in ax.get_xticklabels()] == ["model 1", "model 2", "model 3", "model 4"]
    heights = sorted({round(p.get_height(), 6) for p in fig.axes[0].patches if p.get_height() > 0})
    assert heights == [210.0, 220.0, 230.0, 240.0]
    plt.close(fig)


def test_figures_read_a_written_table_and_reject_bad_ones(table, tmp_path):
    csv_path, json_path = write_results(table.to_dict("records"), tmp_path / "r.csv", tmp_path / "r.json")
    for path in (csv_path, json_path):
        back = read_results(path)
        pd.testing.assert_frame_equal(
            back[table.columns].sort_values("run_id").reset_index(drop=True),
            table.sort_values("run_id").reset_index(drop=True),
            check_dtype=False,
        )
    with pytest.raises(ConfigError, match="lacks the columns"):
        figure5_position_errors(table.drop(columns=["legs_position_error_cm"]))
    with pytest.raises(ConfigError, match="no rows"):
        figure7_accelerations(table, models=(9,))
    with pytest.raises(ConfigError, match="quantity"):
        from hmdlib.plots.figures import errors_figure

        errors_figure(table, "jerk")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ConfigError, match="empty.csv"):
        read_results(tmp_path / "empty.csv")
    with pytest.raises(ConfigError, match="does not exist"):
        read_results(tmp_path / "missing.csv")


def test_select_runs_best_or_by_setting(table):
    best = select_runs(table, models=(1, 2))
    assert set(best) == {1, 2}
    assert best[1]["position_error_cm"] == table[table.model == 1]["position_error_cm"].min()
    picked = select_runs(table, models=(3,), setting={"latent_dim": 30, "num_blocks": 6, "beta": 1.0})
    assert picked[3]["run_id"] == "m3_d30_n6_b1"


def test_qualitative_figure_colours_joints_by_error():
    rng = np.random.default_rng(1)
    from hmdlib.skeleton import REST_JOINTS

    rest = np.asarray(REST_JOINTS, dtype=np.float64) + np.array([0.0, 0.95, 0.0])
    gt = np.repeat(rest[None], 40, 0) + np.linspace(0, 1, 40)[:, None, None] * np.array([0, 0, 1.0])
    noisy = gt + 0.05 * rng.standard_normal(gt.shape)
    fig = figure4_qualitative(gt, {"model 1": noisy, "model 2": gt.copy()}, frames=[15, 25, 39])
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(panels) == 3 * 3
    assert [panels[k].get_ylabel() for k in (0, 3, 6)] == ["ground truth", "model 1", "model 2"]
    assert [panels[k].get_title() for k in range(3)] == ["t = 0.50 s", "t = 0.83 s", "t = 1.30 s"]
    assert len(fig.axes) == 10  # and one colour bar
    # model 1's joints get distinct colours (errors differ), model 2 (perfect) the bottom of the scale
    colours1 = panels[3].collections[0].get_facecolors()
    colours2 = panels[6].collections[0].get_facecolors()
    assert len({tuple(c) for c in np.round(colours1, 4)}) > 5
    assert len({tuple(c) for c in np.round(colours2, 4)}) == 1
    with pytest.raises(ValueError, match="shape"):
        figure4_qualitative(gt, {"bad": gt[:10]})
    with pytest.raises(ValueError, match="frames"):
        figure4_qualitative(gt, {"m": gt}, frames=[99])
    plt.close(fig)


def test_select_runs_breaks_ties_by_run_id(table):
    rows = table[table.model == 1].head(3).copy()
    rows["position_error_cm"] = 1.0
    for order in (rows, rows.iloc[::-1]):
        assert select_runs(order, models=(1,))[1]["run_id"] == min(rows["run_id"])
