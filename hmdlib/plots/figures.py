"""The paper's result figures from a sweep's results table (:mod:`hmdlib.experiments.results`).

* :func:`figure4_qualitative` (Fig. 4): the ground truth and models 1-4 on one walking window, stick
  figures at a few frames with the joints coloured by their position error (Eq. 8 per joint and frame);
  :func:`qualitative_inputs` loads the checkpoints and the data it needs.
* :func:`figure5_position_errors`, :func:`figure6_velocity_errors` (Figs. 5-6): position (Eq. 8) and
  velocity (Eqs. 9-10) errors by model against beta, d and depth n, full body and legs.
* :func:`figure7_accelerations` (Fig. 7): the average acceleration magnitude (Eqs. 11-12) by model, with
  the ground truth's as a reference line.

Every function returns a ``matplotlib.figure.Figure`` (nothing is shown or printed); save it with
``fig.savefig(path, dpi=...)``. ``table`` is a ``pandas.DataFrame`` (:func:`~hmdlib.experiments.read_results`)
or a list of row dicts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import colors as mcolors
from matplotlib.cm import ScalarMappable
from matplotlib.figure import Figure

from hmdlib.errors import ConfigError

__all__ = [
    "FACTOR_LABELS",
    "MODEL_COLORS",
    "model_label",
    "errors_figure",
    "figure5_position_errors",
    "figure6_velocity_errors",
    "figure7_accelerations",
    "figure4_qualitative",
    "walking_window",
    "select_runs",
    "qualitative_inputs",
]

FACTOR_LABELS = {
    "beta": r"$\beta$",
    "latent_dim": "latent dimension $d$",
    "num_blocks": "residual blocks $n$",
}
MODEL_COLORS = {0: "0.45", 1: "tab:blue", 2: "tab:orange", 3: "tab:green", 4: "tab:red"}
_REGIONS = {"full": ("", "full body"), "legs": ("legs_", "legs")}
_QUANTITIES = {
    "position": ("position_error_cm", "position error (cm)"),
    "velocity": ("velocity_error_cm_s", "velocity error (cm/s)"),
}


def model_label(setting: int) -> str:
    """``"model 3"``."""
    return f"model {int(setting)}"


def _frame(table, columns: Sequence[str], models: Sequence[int] | None):
    import pandas as pd

    df = table.copy() if isinstance(table, pd.DataFrame) else pd.DataFrame(list(table))
    missing = [c for c in ("model", *columns) if c not in df.columns]
    if missing:
        raise ConfigError(f"results table lacks the columns {missing}")
    df["model"] = df["model"].astype(int)
    if models is not None:
        df = df[df["model"].isin([int(m) for m in models])]
    df = df.dropna(subset=list(columns))
    if df.empty:
        raise ConfigError(f"results table has no rows with {list(columns)} for models {models}")
    df["model_label"] = df["model"].map(model_label)
    return df


def _palette(df) -> dict[str, Any]:
    return {model_label(m): MODEL_COLORS.get(m, "k") for m in sorted(df["model"].unique())}


def _hue_order(df) -> list[str]:
    return [model_label(m) for m in sorted(df["model"].unique())]


def errors_figure(
    table,
    quantity: str = "position",
    models: Sequence[int] | None = (1, 2, 3, 4),
    factors: Sequence[str] = ("beta", "latent_dim", "num_blocks"),
    regions: Sequence[str] = ("full", "legs"),
    panel_size: tuple[float, float] = (3.4, 2.8),
) -> Figure:
    """Errors by model against each hyper-parameter (Figs. 5-6): one row per body region, one column per factor.

    quantity: "position" (Eq. 8, cm) or "velocity" (Eqs. 9-10, cm/s); regions: "full" and/or "legs";
    factors: table columns on the x axes. Each point is the mean over the runs with that factor value (the
    other hyper-parameters vary), the bars span their minimum to maximum. Returns the Figure.
    """
    import seaborn as sns

    if quantity not in _QUANTITIES:
        raise ConfigError(f"quantity: expected one of {sorted(_QUANTITIES)}, got {quantity!r}")
    bad = [r for r in regions if r not in _REGIONS]
    if bad or not regions:
        raise ConfigError(f"regions: expected a non-empty subset of {sorted(_REGIONS)}, got {list(regions)}")
    if not factors:
        raise ConfigError("factors: need at least one factor")
    column, ylabel = _QUANTITIES[quantity]
    metrics = [_REGIONS[r][0] + column for r in regions]
    df = _frame(table, [*metrics, *factors], models)
    fig, axes = plt.subplots(
        len(regions),
        len(factors),
        figsize=(panel_size[0] * len(factors), panel_size[1] * len(regions)),
        squeeze=False,
        sharey="row",
        layout="constrained",
    )
    palette, hue_order = _palette(df), _hue_order(df)
    for i, region in enumerate(regions):
        for j, factor in enumerate(factors):
            ax = axes[i, j]
            order = sorted(df[factor].unique())
            sns.pointplot(
                data=df,
                x=factor,
                y=metrics[i],
                hue="model_label",
                order=order,
                hue_order=hue_order,
                palette=palette,
                errorbar=("pi", 100),
                dodge=0.4 if len(hue_order) > 1 else False,
                markersize=5,
                linewidth=1.5,
                capsize=0.08,
                ax=ax,
            )
            ax.set_xticks(range(len(order)), [format(v, "g") for v in order])
            ax.set_xlabel(FACTOR_LABELS.get(factor, factor))
            ax.set_ylabel(f"{_REGIONS[region][1]}\n{ylabel}" if j == 0 else "")
            ax.grid(axis="y", alpha=0.3)
            legend = ax.get_legend()
            if legend is not None:
                legend.remove()
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncols=len(labels), frameon=False)
    return fig


def figure5_position_errors(table, models: Sequence[int] | None = (1, 2, 3, 4), **kwargs) -> Figure:
    """Fig. 5: position errors (Eq. 8, cm) by model, beta, d and depth; full body and legs."""
    return errors_figure(table, "position", models, **kwargs)


def figure6_velocity_errors(table, models: Sequence[int] | None = (1, 2, 3, 4), **kwargs) -> Figure:
    """Fig. 6: velocity errors (Eqs. 9-10, cm/s) by model, beta, d and depth; full body and legs."""
    return errors_figure(table, "velocity", models, **kwargs)


def figure7_accelerations(
    table,
    models: Sequence[int] | None = (1, 2, 3, 4),
    hue: str = "beta",
    regions: Sequence[str] = ("full", "legs"),
    panel_size: tuple[float, float] = (4.6, 3.0),
) -> Figure:
    """Fig. 7: mean acceleration magnitude of the generated motion (Eqs. 11-12, cm/s^2) by model, bars per
    ``hue`` value (mean over the other hyper-parameters), with the ground truth's as a dashed line.

    The reference is the table's mean ``gt_acceleration_cm_s2`` (the same test windows for every run).
    """
    import seaborn as sns

    bad = [r for r in regions if r not in _REGIONS]
    if bad or not regions:
        raise ConfigError(f"regions: expected a non-empty subset of {sorted(_REGIONS)}, got {list(regions)}")
    cols = [f"{_REGIONS[r][0]}{k}" for r in regions for k in ("acceleration_cm_s2", "gt_acceleration_cm_s2")]
    df = _frame(table, [*cols, hue], models)
    df["_hue"] = df[hue].map(lambda v: format(v, "g"))
    hue_order = [format(v, "g") for v in sorted(df[hue].unique())]
    fig, axes = plt.subplots(
        1,
        len(regions),
        figsize=(panel_size[0] * len(regions), panel_size[1]),
        squeeze=False,
        layout="constrained",
    )
    for ax, region in zip(axes[0], regions, strict=True):
        prefix, name = _REGIONS[region]
        sns.barplot(
            data=df,
            x="model_label",
            y=f"{prefix}acceleration_cm_s2",
            hue="_hue",
            order=_hue_order(df),
            hue_order=hue_order,
            palette="crest",
            errorbar=None,
            ax=ax,
        )
        gt = float(df[f"{prefix}gt_acceleration_cm_s2"].mean())
        ax.axhline(gt, color="k", ls="--", lw=1.2, label="ground truth")
        ax.set_xlabel("")
        ax.set_ylabel(f"{name}\nacceleration (cm/s$^2$)")
        ax.grid(axis="y", alpha=0.3)
        ax.set_ylim(0, 1.15 * max(gt, float(df[f"{prefix}acceleration_cm_s2"].max())))
        ax.tick_params(axis="x", labelsize=8)
        ax.legend(
            title=FACTOR_LABELS.get(hue, hue),
            fontsize=8,
            title_fontsize=8,
            frameon=False,
            loc="upper left",
            bbox_to_anchor=(1.0, 1.0),
        )
    return fig


# ---- Fig. 4 -----------------------------------------------------------------------------------------------
def figure4_qualitative(
    ground_truth,
    predictions: Mapping[str, Any],
    frames: Sequence[int] | None = None,
    *,
    num_frames: int = 4,
    view: str = "side",
    cmap: str = "magma_r",
    vmax: float | None = None,
    fps: float = 30.0,
    cell_size: tuple[float, float] = (1.9, 2.3),
) -> Figure:
    """Fig. 4: stick figures of the ground truth (first row) and each prediction (one row each) at a few
    frames (columns), the joints of a prediction coloured by their position error (cm).

    ground_truth: joint positions shape=[T, 22, 3] (metres, the window's frame, Y up);
    predictions: ``{label: [T, 22, 3]}`` in the same frame; frames: frame indices (default ``num_frames``
    evenly spaced from frame 15, the first with a full history, to the last); vmax: top of the error
    colour scale (default the largest error shown).
    """
    from hmdlib.plots.skeleton import plot_skeleton

    gt = np.asarray(ground_truth, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (22, 3):
        raise ValueError(f"ground_truth must have shape (T, 22, 3), got {gt.shape}")
    if not predictions:
        raise ValueError("predictions must hold at least one [T, 22, 3] array")
    preds = {k: np.asarray(v, dtype=np.float64) for k, v in predictions.items()}
    for k, v in preds.items():
        if v.shape != gt.shape:
            raise ValueError(f"predictions[{k!r}] has shape {v.shape}, ground_truth {gt.shape}")
    T = gt.shape[0]
    if frames is None:
        frames = np.unique(np.linspace(min(15, T - 1), T - 1, num_frames).round().astype(int)).tolist()
    frames = [int(f) for f in frames]
    if not frames or any(not 0 <= f < T for f in frames):
        raise ValueError(f"frames must be non-empty indices in [0, {T}), got {frames}")
    errors = {k: 100.0 * np.linalg.norm(v - gt, axis=-1) for k, v in preds.items()}  # [T, 22] cm
    top = vmax if vmax is not None else max(float(e[frames].max()) for e in errors.values())
    norm = mcolors.Normalize(0.0, max(top, 1e-6))
    rows = [("ground truth", gt, None), *((k, preds[k], errors[k]) for k in preds)]
    fig, axes = plt.subplots(
        len(rows),
        len(frames),
        figsize=(cell_size[0] * len(frames) + 1.0, cell_size[1] * len(rows)),
        squeeze=False,
        layout="constrained",
    )
    for i, (label, x, err) in enumerate(rows):
        for j, f in enumerate(frames):
            ax = axes[i, j]
            plot_skeleton(
                ax,
                x[f],
                view=view,
                joint_colors=None if err is None else err[f],
                cmap=cmap,
                vmin=norm.vmin,
                vmax=norm.vmax,
                linewidth=1.8,
                joint_size=14,
            )
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"t = {f / fps:.2f} s", fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=9)
            if err is not None:
                ax.text(0.02, 0.98, f"{err[f].mean():.1f} cm", transform=ax.transAxes, va="top", fontsize=7)
    fig.colorbar(
        ScalarMappable(norm=norm, cmap=plt.get_cmap(cmap)),
        ax=axes[:, -1].tolist(),
        shrink=0.6,
        label="joint position error (cm)",
    )
    return fig


def walking_window(windows, activity: str = "walk") -> int:
    """Index of the window with the largest fraction of ``activity`` frames (the synthetic data's
    ``activity`` factor); 0 when the windows carry no activity factor (real data) or none walks."""
    from hmdlib.data.synthetic import ACTIVITY_NAMES

    if "activity" not in getattr(windows, "factor_names", ()) or len(windows) == 0:
        return 0
    code = ACTIVITY_NAMES.index(activity)
    best, best_fraction, start = 0, 0.0, 0
    for batch in windows.iterate(256, shuffle=False):
        fractions = (batch.factors["activity"] == code).double().mean(-1)
        k = int(fractions.argmax())
        if float(fractions[k]) > best_fraction:
            best, best_fraction = start + k, float(fractions[k])
        start += len(batch)
    return best


def select_runs(
    table, models: Sequence[int] = (1, 2, 3, 4), setting: Mapping[str, Any] | None = None
) -> dict[int, dict[str, Any]]:
    """One row per model: the one matching ``setting`` (e.g. ``{"latent_dim": 30, "num_blocks": 3,
    "beta": 0.01}``), or, without it, the lowest ``position_error_cm`` (ties: the first ``run_id``). Models without rows are left out."""
    df = _frame(table, ["position_error_cm"], models)
    if setting:
        for k, v in setting.items():
            if k not in df.columns:
                raise ConfigError(f"setting: the results table has no column {k!r}")
            df = df[np.isclose(df[k].astype(float), float(v))]
    out = {}
    for m, group in df.groupby("model"):
        keys = ["position_error_cm", "run_id"] if "run_id" in group.columns else ["position_error_cm"]
        out[int(m)] = group.sort_values(keys, kind="stable").iloc[0].to_dict()  # ties: the first run id
    if not out:
        raise ConfigError(
            f"results table has no runs of models {list(models)} with setting {dict(setting or {})}"
        )
    return out


def qualitative_inputs(
    table,
    models: Sequence[int] = (1, 2, 3, 4),
    setting: Mapping[str, Any] | None = None,
    data=None,
    window: int | None = None,
    cache_dir=None,
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    """What :func:`figure4_qualitative` draws, from the checkpoints named in the table.

    Runs: :func:`select_runs`; data: the runs' ``PreparedData`` (default: prepared from the first run's
    config; a ConfigError when its manifest hash is not the one the checkpoints were trained on); window: a test-window index (default :func:`walking_window`). Returns
    ``(ground_truth [L, 22, 3], {label: [L, 22, 3]}, info)`` with info naming the window and the runs.
    """
    from hmdlib.experiments.sweep import prepare_sweep_data
    from hmdlib.models.predict import predict
    from hmdlib.training import load_checkpoint

    rows = select_runs(table, models, setting)
    loaded = {m: load_checkpoint(row["checkpoint"]) for m, row in rows.items()}
    if data is None:
        data = prepare_sweep_data(next(iter(loaded.values()))[1], cache_dir)
    for m, (_, _, meta) in loaded.items():
        if meta.get("manifest_hash") != data.manifest_hash:
            raise ConfigError(
                f"run {rows[m]['run_id']} was trained on other data (manifest {meta.get('manifest_hash')}) "
                f"than the data given or prepared now ({data.manifest_hash}); pass the runs' data"
            )
    if len(data.test) == 0:
        raise ConfigError("the data have no test windows")
    index = walking_window(data.test) if window is None else int(window)
    if not 0 <= index < len(data.test):
        raise ConfigError(f"window: {index} is not a test-window index (0..{len(data.test) - 1})")
    one = data.test.subset([index])
    gt = one.batch(np.arange(1)).global_poses[0, ..., :3, 3].double().numpy()
    preds = {}
    for m, (model, _, _) in loaded.items():
        poses = predict(model, one, mode="mean")[0]
        preds[f"{model_label(m)} ({rows[m]['run_id']})"] = poses[..., :3, 3].double().numpy()
    info = {
        "window": index,
        **data.test.window_info(index),
        "runs": {m: r["run_id"] for m, r in rows.items()},
    }
    return gt, preds, info
