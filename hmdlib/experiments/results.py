"""The sweep's results table: one row per finished run (config fields + test metrics), as CSV and JSON.

Columns: ``run_id``, ``model`` (the setting, 0-4), every RunConfig field but ``device``, the run's
bookkeeping (``config_hash``, ``manifest_hash``, ``run_dir``, ``checkpoint``, ``depends_on``, ``epochs``, ``best_epoch``,
``stopped_early``, ``train_seconds``, ``val_loss``, ``val_kl``), then the metrics of
:func:`hmdlib.evaluation.evaluate_poses` (units in their names: ``position_error_cm``,
``legs_velocity_error_cm_s``, ``acceleration_cm_s2``, ``gt_acceleration_cm_s2``, ...).

Both files are written atomically (:mod:`hmdlib.atomic_write`); JSON is
``{"format": ..., "columns": [...], "rows": [...]}``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hmdlib.atomic_write import atomic_write_json, atomic_write_text
from hmdlib.errors import ConfigError

__all__ = [
    "TABLE_FORMAT",
    "REQUIRED_COLUMNS",
    "row_sort_key",
    "table_columns",
    "merge_rows",
    "write_results",
    "read_rows",
    "read_results",
]

TABLE_FORMAT = "hmdlib-sweep-results-v1"
REQUIRED_COLUMNS = ("run_id", "model", "latent_dim", "num_blocks", "beta")
"""Columns every results table has (the figures need them, plus the metric columns they plot)."""
_LEADING = REQUIRED_COLUMNS


def row_sort_key(row: dict[str, Any]) -> tuple:
    """Plan order: (d, n), model 0 first, then beta, then model."""
    return (
        int(row.get("latent_dim", 0)),
        int(row.get("num_blocks", 0)),
        int(row.get("model", 0)) != 0,
        float(row.get("beta", 0.0)),
        int(row.get("model", 0)),
        str(row.get("run_id", "")),
    )


def table_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The identifying columns first, then every other column in first-seen order."""
    cols = list(_LEADING)
    for row in rows:
        for k in row:
            if k not in cols:
                cols.append(k)
    return cols


def _json_value(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_results(
    rows: Sequence[dict[str, Any]], csv_path: str | Path, json_path: str | Path
) -> tuple[Path, Path]:
    """Write ``rows`` (sorted by :func:`row_sort_key`) to ``csv_path`` and ``json_path``, atomically.

    NaN metrics become empty CSV cells and JSON ``null``. Returns the two paths.
    """
    rows = sorted((dict(r) for r in rows), key=row_sort_key)
    for i, row in enumerate(rows):
        missing = [c for c in REQUIRED_COLUMNS if c not in row]
        if missing:
            raise ConfigError(f"results row {i} ({row.get('run_id', '?')}) lacks the columns {missing}")
    cols = table_columns(rows)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if _json_value(v) is None else v) for k, v in row.items()})
    csv_path, json_path = Path(csv_path), Path(json_path)
    atomic_write_text(csv_path, buf.getvalue())
    payload = {
        "format": TABLE_FORMAT,
        "columns": cols,
        "rows": [{k: _json_value(row.get(k)) for k in cols} for row in rows],
    }
    atomic_write_json(json_path, payload, indent=1)
    return csv_path, json_path


def read_rows(json_path: str | Path) -> list[dict[str, Any]]:
    """The rows of a results JSON written by :func:`write_results`; raises ConfigError naming the file."""
    path = Path(json_path)
    try:
        payload = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"results file {path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"results file {path} is not valid JSON: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != TABLE_FORMAT:
        raise ConfigError(f"results file {path} is not an hmdlib sweep table (format {TABLE_FORMAT!r})")
    rows = payload.get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ConfigError(f"results file {path}: 'rows' must be a list of objects")
    return rows


def merge_rows(existing_json: str | Path, new_rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``new_rows`` plus the rows of ``existing_json`` (if it is a valid table) for other run ids.

    So the table of a sweep folder accumulates over calls that sweep different subsets.
    """
    try:
        old = read_rows(existing_json)
    except ConfigError:
        old = []
    new_ids = {r["run_id"] for r in new_rows}
    return sorted([r for r in old if r.get("run_id") not in new_ids] + list(new_rows), key=row_sort_key)


def read_results(path: str | Path):
    """A results table (``.csv`` or ``.json``) as a ``pandas.DataFrame``.

    Raises ConfigError naming the file when it is missing, unreadable, empty or lacks
    :data:`REQUIRED_COLUMNS`.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"results file {path} does not exist")
    if path.suffix.lower() == ".json":
        frame = pd.DataFrame(read_rows(path))
    elif path.suffix.lower() == ".csv":
        try:
            frame = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise ConfigError(f"results file {path} is not a readable CSV table: {exc}") from None
    else:
        raise ConfigError(f"results file {path}: expected a .csv or .json table")
    if frame.empty:
        raise ConfigError(f"results file {path} has no rows")
    missing = [c for c in REQUIRED_COLUMNS if c not in frame.columns]
    if missing:
        raise ConfigError(f"results file {path} lacks the columns {missing}")
    return frame
