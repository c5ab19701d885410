"""The recorded headset log: a documented file format for ``hmd stream`` (CSV or JSON lines).

Both formats hold, per sample, the time in seconds and for each tracker (``head``, ``left``, ``right``) a
position (metres), a quaternion ``(x, y, z, w)`` and a validity flag, in one device convention
(:mod:`hmdlib.headset.conventions`). Samples are in time order (equal times: a repeated sample).
Values of an invalid tracker are ignored: empty, ``nan``, zeros (what some runtimes report) or stale. A
tracker flagged valid whose values hold NaN/inf, or whose position is exactly (0, 0, 0) (what some runtimes
report for a lost controller), is taken as lost too (:func:`reported_lost`), never fed to a model.

**CSV** (``.csv``): optional ``# key: value`` lines first (``# convention: unity``), then a header with the
25 columns ``time, head_px, head_py, head_pz, head_qx, head_qy, head_qz, head_qw, head_valid, left_px, ...,
left_valid, right_px, ..., right_valid`` (any order; valid is ``1``/``0`` or ``true``/``false``), one row
per sample::

    # format: hmdlib-headset-log
    # convention: unity
    time,head_px,head_py,head_pz,head_qx,head_qy,head_qz,head_qw,head_valid,left_px,...,right_valid
    0.000000,0.0312,1.6021,0.0148,0.01234,-0.20211,0.00311,0.97927,1,...,1

**JSON lines** (``.jsonl``): an optional first line ``{"format": "hmdlib-headset-log", "convention":
"unity"}``, then one object per sample::

    {"time": 0.0111, "head": {"position": [x, y, z], "quaternion": [x, y, z, w], "valid": true},
     "left": {...}, "right": {"valid": false}}

A tracker that is ``null``, left out or has ``"valid": false`` is invalid; ``"valid"`` defaults to true.
The keys are those above and no others: an unknown key (``"lefthand"``, ``"vaild"``) is an error naming it,
since a misspelled tracker would otherwise be read as a lost one. In CSV, the 25 columns and no others (an unnamed, empty
column, as a trailing comma makes, is allowed).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from hmdlib.atomic_write import atomic_write_text
from hmdlib.errors import ConfigError
from hmdlib.headset.conventions import QUATERNION_TOLERANCE, get_convention
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.headset.offsets import TRACKERS

Tensor = torch.Tensor

__all__ = [
    "HeadsetLog",
    "read_headset_log",
    "write_headset_log",
    "reported_lost",
    "LOG_FORMAT",
    "CSV_COLUMNS",
]

LOG_FORMAT = "hmdlib-headset-log"
_FIELDS = ("px", "py", "pz", "qx", "qy", "qz", "qw", "valid")
CSV_COLUMNS = ("time", *(f"{t}_{f}" for t in TRACKERS for f in _FIELDS))
"""The 25 columns of the CSV format."""
_JSON_HEADER_KEYS = ("format", "convention")
_JSON_SAMPLE_KEYS = ("time", *TRACKERS)
_JSON_TRACKER_KEYS = ("position", "quaternion", "valid")


def reported_lost(positions: Tensor, quaternions: Tensor) -> Tensor:
    """Samples that a runtime reports for a lost tracker whatever its flag says: NaN/inf in the position
    or the quaternion, or the position exactly (0, 0, 0). positions [..., 3], quaternions [..., 4] -> [...] bool.
    """
    positions = torch.as_tensor(positions, dtype=torch.float64)
    quaternions = torch.as_tensor(quaternions, dtype=torch.float64)
    finite = torch.isfinite(positions).all(-1) & torch.isfinite(quaternions).all(-1)
    return ~finite | (positions == 0).all(-1)


@dataclass(frozen=True)
class HeadsetLog:
    """A headset log in memory: times [N] float64 (s); positions [N, 3, 3] and quaternions [N, 3, 4]
    (x, y, z, w) float64, trackers in :data:`~hmdlib.headset.offsets.TRACKERS` order; valid [N, 3] bool;
    convention: the name of its convention, or None when the file does not say; source: the file.
    ``valid`` is the file's flags and not :func:`reported_lost` (NaN/inf, or a position of exactly zero)."""

    times: Tensor
    positions: Tensor
    quaternions: Tensor
    valid: Tensor
    convention: str | None = None
    source: str = "<memory>"

    def __post_init__(self):
        N = self.times.shape[0] if self.times.ndim == 1 else -1
        if (
            N < 1
            or tuple(self.positions.shape) != (N, 3, 3)
            or tuple(self.quaternions.shape) != (N, 3, 4)
            or tuple(self.valid.shape) != (N, 3)
        ):
            raise HeadsetInputError(
                f"{self.source}: a headset log needs times [N], positions [N, 3, 3], quaternions [N, 3, 4] and "
                f"valid [N, 3] with N >= 1, got {tuple(self.times.shape)}, {tuple(self.positions.shape)}, "
                f"{tuple(self.quaternions.shape)}, {tuple(self.valid.shape)}"
            )
        if self.convention is not None:
            try:
                get_convention(self.convention)
            except ConfigError as exc:
                raise ConfigError(f"{self.source}: {exc}") from None
        valid = torch.as_tensor(self.valid, dtype=torch.bool)
        object.__setattr__(self, "valid", valid & ~reported_lost(self.positions, self.quaternions))
        self.check()

    @property
    def num_samples(self) -> int:
        return int(self.times.shape[0])

    def check(self) -> None:
        """Valid samples with unit quaternions (NaN/inf ones are lost: :func:`reported_lost`); timestamps
        finite and non-decreasing. Raises
        :class:`~hmdlib.headset.errors.HeadsetInputError` naming the file, sample and tracker."""
        t = self.times
        if not torch.isfinite(t).all():
            n = int(torch.nonzero(~torch.isfinite(t))[0, 0])
            raise HeadsetInputError(f"{self.source}: sample {n}: the time is NaN or inf")
        back = torch.nonzero(t[1:] < t[:-1])
        if back.numel():
            n = int(back[0, 0]) + 1
            raise HeadsetInputError(
                f"{self.source}: timestamps go backwards at sample {n} ({t[n - 1].item():.6f} s, then "
                f"{t[n].item():.6f} s); samples must be in time order"
            )
        norm = torch.where(self.valid, self.quaternions.norm(dim=-1), torch.ones(()))
        bad = (norm - 1).abs() > QUATERNION_TOLERANCE
        if bad.any():
            n, k = (int(i) for i in torch.nonzero(bad)[0])
            raise HeadsetInputError(
                f"{self.source}: sample {n} (t = {t[n].item():.6f} s), {TRACKERS[k]}: quaternion "
                f"{self.quaternions[n, k].tolist()} has norm {norm[n, k].item():.6f}, not 1 within "
                f"{QUATERNION_TOLERANCE:g} (order (x, y, z, w))"
            )


def read_headset_log(path: str | Path) -> HeadsetLog:
    """Read a ``.csv`` or ``.jsonl`` headset log (module docstring). Raises HeadsetInputError naming the
    file and line for a malformed file, or ConfigError for an unknown convention in its header."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark (spreadsheet exports) is not text
    except (OSError, UnicodeDecodeError) as exc:
        raise HeadsetInputError(f"{path}: cannot read the headset log ({exc})") from None
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _read_csv(text, str(path))
    if suffix in (".jsonl", ".ndjson"):
        return _read_jsonl(text, str(path))
    raise HeadsetInputError(f"{path}: unknown headset log format {suffix!r}; use .csv or .jsonl")


def _log(rows: list, convention, source: str) -> HeadsetLog:
    if not rows:
        raise HeadsetInputError(f"{source}: no samples")
    times = torch.tensor([r[0] for r in rows], dtype=torch.float64)
    positions = torch.tensor([r[1] for r in rows], dtype=torch.float64)
    quaternions = torch.tensor([r[2] for r in rows], dtype=torch.float64)
    valid = torch.tensor([r[3] for r in rows], dtype=torch.bool)
    return HeadsetLog(times, positions, quaternions, valid, convention, source)


def _number(text: str, where: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "null", "none"):
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise HeadsetInputError(f"{where}: {text!r} is not a number") from None


def _flag(value, where: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "1.0"):
        return True
    if text in ("0", "false", "no", "0.0", ""):
        return False
    raise HeadsetInputError(f"{where}: validity flag {value!r} is not 1/0 or true/false")


def _read_csv(text: str, source: str) -> HeadsetLog:
    lines = text.splitlines()
    meta, body_start = {}, 0
    for body_start, line in enumerate(lines):  # noqa: B007 (used after the loop)
        if not line.startswith("#"):
            break
        key, sep, value = line[1:].partition(":")
        if sep:
            meta[key.strip().lower()] = value.strip()
    else:
        body_start = len(lines)
    reader = csv.reader(lines[body_start:])
    header = next(reader, None)
    if header is None:
        raise HeadsetInputError(f"{source}: no header row (expected the columns {', '.join(CSV_COLUMNS)})")
    header = [h.strip().lower() for h in header]
    repeated = sorted({c for c in CSV_COLUMNS if header.count(c) > 1})
    if repeated:
        raise HeadsetInputError(f"{source}: the header has the columns {repeated} more than once")
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise HeadsetInputError(
            f"{source}: the header lacks the columns {missing} (format in docs/headset.md)"
        )
    unknown = [h for h in header if h not in CSV_COLUMNS and h != ""]  # "": a trailing comma, checked per row
    if unknown:  # a column that is not read is data dropped silently
        raise HeadsetInputError(
            f"{source}: the header has unknown columns {unknown}; the format has exactly the columns "
            f"{', '.join(CSV_COLUMNS)} (docs/headset.md)"
        )
    col = {c: header.index(c) for c in CSV_COLUMNS}
    rows = []
    for n, record in enumerate(reader):
        line_no = body_start + 2 + n
        if not record or all(not f.strip() for f in record):
            continue
        where = f"{source}:{line_no}"
        if len(record) != len(header):
            raise HeadsetInputError(f"{where}: {len(record)} fields, the header has {len(header)}")
        if any(record[k].strip() for k, h in enumerate(header) if h == ""):
            raise HeadsetInputError(f"{where}: a value under a column without a name")
        t = _number(record[col["time"]], where)
        pos, quat, val = [], [], []
        for tracker in TRACKERS:
            values = [_number(record[col[f"{tracker}_{f}"]], f"{where} ({tracker}_{f})") for f in _FIELDS[:7]]
            pos.append(values[:3])
            quat.append(values[3:])
            val.append(_flag(record[col[f"{tracker}_valid"]], f"{where} ({tracker}_valid)"))
        rows.append((t, pos, quat, val))
    return _log(rows, meta.get("convention"), source)


def _read_jsonl(text: str, source: str) -> HeadsetLog:
    convention, rows = None, []
    for n, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        where = f"{source}:{n + 1}"
        try:
            obj = json.loads(line)
        except ValueError as exc:
            raise HeadsetInputError(f"{where}: not a JSON object ({exc})") from None
        if not isinstance(obj, dict):
            raise HeadsetInputError(f"{where}: not a JSON object")
        if "format" in obj and not rows:
            if obj["format"] != LOG_FORMAT:
                raise HeadsetInputError(f"{where}: format {obj['format']!r} is not {LOG_FORMAT!r}")
            _check_keys(obj, _JSON_HEADER_KEYS, "the header", where)
            convention = obj.get("convention")
            continue
        # a misspelled tracker ("lefthand") would otherwise be read as a lost one, silently
        _check_keys(obj, _JSON_SAMPLE_KEYS, "a sample", where)
        if "time" not in obj:
            raise HeadsetInputError(f"{where}: a sample needs a 'time' (seconds)")
        t = _json_number(obj["time"], f"{where} (time)")
        pos, quat, val = [], [], []
        for tracker in TRACKERS:
            entry = obj.get(tracker)
            if entry is None:
                pos.append([math.nan] * 3), quat.append([math.nan] * 4), val.append(False)
                continue
            if not isinstance(entry, dict):
                raise HeadsetInputError(f"{where}: {tracker} must be an object or null")
            _check_keys(entry, _JSON_TRACKER_KEYS, tracker, where)  # "vaild": false would read as valid
            ok = _flag(entry.get("valid", True), f"{where} ({tracker}.valid)")
            p = _json_vector(entry.get("position"), 3, f"{where} ({tracker}.position)", ok)
            q = _json_vector(entry.get("quaternion"), 4, f"{where} ({tracker}.quaternion)", ok)
            pos.append(p), quat.append(q), val.append(ok)
        rows.append((t, pos, quat, val))
    return _log(rows, convention, source)


def _check_keys(obj: dict, known: tuple[str, ...], what: str, where: str) -> None:
    unknown = [k for k in obj if k not in known]
    if unknown:
        raise HeadsetInputError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
            f"{what}; the known keys are {', '.join(known)} (format in docs/headset.md)"
        )


def _json_number(value, where: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise HeadsetInputError(f"{where}: {value!r} is not a number")
    return float(value)


def _json_vector(value, size: int, where: str, required: bool) -> list[float]:
    if value is None:
        if required:
            raise HeadsetInputError(f"{where}: missing (a valid tracker needs a position and a quaternion)")
        return [math.nan] * size
    if not isinstance(value, list) or len(value) != size:
        raise HeadsetInputError(f"{where}: expected a list of {size} numbers, got {value!r}")
    return [_json_number(v, where) for v in value]


def write_headset_log(path: str | Path, log: HeadsetLog, decimals: int = 6) -> Path:
    """Write ``log`` as ``.csv`` or ``.jsonl`` (by the suffix), atomically. Invalid trackers are written as
    given (zeros stay zeros; NaN becomes an empty CSV field or JSON null)."""
    path = Path(path)
    suffix = path.suffix.lower()
    fmt = f"{{:.{decimals}f}}"

    def num(x: float) -> str:
        return "" if not math.isfinite(x) else fmt.format(x)

    if suffix == ".csv":
        out = io.StringIO()
        out.write(f"# format: {LOG_FORMAT}\n")
        if log.convention:
            out.write(f"# convention: {log.convention}\n")
        out.write(",".join(CSV_COLUMNS) + "\n")
        for n in range(log.num_samples):
            fields = [num(float(log.times[n]))]
            for k in range(3):
                fields += [num(float(v)) for v in log.positions[n, k]]
                fields += [num(float(v)) for v in log.quaternions[n, k]]
                fields.append("1" if bool(log.valid[n, k]) else "0")
            out.write(",".join(fields) + "\n")
        return atomic_write_text(path, out.getvalue())
    if suffix in (".jsonl", ".ndjson"):
        lines = [json.dumps({"format": LOG_FORMAT, "convention": log.convention})]

        def vec(v: Tensor) -> list:
            return [None if not math.isfinite(float(x)) else round(float(x), decimals) for x in v]

        for n in range(log.num_samples):
            obj = {"time": round(float(log.times[n]), decimals)}
            for k, tracker in enumerate(TRACKERS):
                obj[tracker] = {
                    "position": vec(log.positions[n, k]),
                    "quaternion": vec(log.quaternions[n, k]),
                    "valid": bool(log.valid[n, k]),
                }
            lines.append(json.dumps(obj))
        return atomic_write_text(path, "\n".join(lines) + "\n")
    raise HeadsetInputError(f"{path}: unknown headset log format {suffix!r}; use .csv or .jsonl")
