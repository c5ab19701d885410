"""The headset log format: CSV and JSON lines round trips, the committed example log, bad files."""

from __future__ import annotations

import math

import pytest
import torch

from hmdlib.errors import ConfigError
from hmdlib.headset import CSV_COLUMNS, HeadsetInputError, HeadsetLog, read_headset_log, write_headset_log
from tests.conftest import ROOT

EXAMPLE = ROOT / "examples" / "headset_unity_90hz.csv"


@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_round_trip(unity_log, tmp_path, suffix):
    log, _ = unity_log
    path = write_headset_log(tmp_path / f"log{suffix}", log)
    back = read_headset_log(path)
    assert back.convention == "unity" and back.num_samples == log.num_samples
    assert torch.equal(back.valid, log.valid)
    assert torch.allclose(back.times, log.times, atol=1e-6)
    v = log.valid[..., None]
    assert torch.allclose(torch.where(v, back.positions, 0), torch.where(v, log.positions, 0), atol=1e-6)
    assert torch.allclose(torch.where(v, back.quaternions, 0), torch.where(v, log.quaternions, 0), atol=1e-6)


def test_the_example_log_is_a_device_log():
    log = read_headset_log(EXAMPLE)
    assert log.convention == "unity"
    dt = log.times[1:] - log.times[:-1]
    assert 80 < 1 / dt[dt > 0].median().item() < 100  # 90 Hz
    assert (dt == 0).sum() == 1  # one repeated sample
    assert (~log.valid[:, 1]).any() and log.valid[:, [0, 2]].all()  # the left controller drops out
    assert EXAMPLE.stat().st_size < 20_000


def _write(tmp_path, text: str, name: str = "bad.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _row(t: float, q=(0, 0, 0, 1), valid=(1, 1, 1), head_p=("0", "1.6", "0"), left_q=None) -> str:
    fields = [str(t)]
    for k in range(3):
        p = head_p if k == 0 else ("0.1", "1.0", "0.2")
        qk = left_q if (k == 1 and left_q is not None) else q
        fields += [*p, *(str(v) for v in qk), str(valid[k])]
    return ",".join(fields)


def test_bad_files_are_named(tmp_path):
    header = "# convention: unity\n" + ",".join(CSV_COLUMNS) + "\n"
    path = _write(tmp_path, header + _row(0.0) + "\n" + _row(0.01, q=(0, 0, 0, 3)) + "\n")
    with pytest.raises(HeadsetInputError, match=r"bad.csv: sample 1 .* head: quaternion .* norm 3\.000000"):
        read_headset_log(path)
    path = _write(tmp_path, header + _row(0.02) + "\n" + _row(0.01) + "\n")
    with pytest.raises(HeadsetInputError, match="timestamps go backwards at sample 1"):
        read_headset_log(path)
    # NaN in a sample flagged valid, or a position of exactly (0, 0, 0): a lost tracker, not an error
    path = _write(tmp_path, header + _row(0.0, head_p=("nan", "1.6", "0")) + "\n" + _row(0.01) + "\n")
    assert read_headset_log(path).valid[:, 0].tolist() == [False, True]
    path = _write(tmp_path, header + _row(0.0, head_p=("0", "0", "0")) + "\n")
    assert read_headset_log(path).valid[0].tolist() == [False, True, True]
    path = _write(tmp_path, header + _row(0.0, head_p=("x", "1.6", "0")) + "\n")
    with pytest.raises(HeadsetInputError, match=r"bad.csv:3 \(head_px\): 'x' is not a number"):
        read_headset_log(path)
    path = _write(tmp_path, "time,head_px\n0,0\n")
    with pytest.raises(HeadsetInputError, match="the header lacks the columns"):
        read_headset_log(path)
    path = _write(tmp_path, "# convention: vive\n" + ",".join(CSV_COLUMNS) + "\n" + _row(0.0) + "\n")
    with pytest.raises(ConfigError, match="unknown headset convention 'vive'"):
        read_headset_log(path)
    path = _write(
        tmp_path, '{"time": 0, "head": {"position": [0, 1], "quaternion": [0, 0, 0, 1]}}\n', "bad.jsonl"
    )
    with pytest.raises(HeadsetInputError, match=r"bad.jsonl:1 \(head.position\): expected a list of 3"):
        read_headset_log(path)
    with pytest.raises(HeadsetInputError, match="unknown headset log format '.txt'"):
        read_headset_log(_write(tmp_path, "", "log.txt"))
    # an invalid tracker's values are ignored (zeros, NaN, empty)
    path = _write(tmp_path, header + _row(0.0, left_q=(0, 0, 0, 0), valid=(1, 0, 1)) + "\n")
    assert read_headset_log(path).valid.tolist() == [[True, False, True]]


def test_shapes_are_checked():
    with pytest.raises(HeadsetInputError, match="a headset log needs times"):
        HeadsetLog(
            torch.zeros(2), torch.zeros(2, 3, 3), torch.zeros(2, 3, 3), torch.ones(2, 3, dtype=torch.bool)
        )
    nan = torch.full((1, 3, 3), math.nan)
    log = HeadsetLog(
        torch.zeros(1), nan, torch.full((1, 3, 4), math.nan), torch.zeros(1, 3, dtype=torch.bool)
    )
    assert log.num_samples == 1


def test_a_header_convention_error_names_the_file(tmp_path):
    csv_path = tmp_path / "take.csv"
    csv_path.write_text("# convention: vive\n" + ",".join(CSV_COLUMNS) + "\n" + _row(0.0) + "\n")
    with pytest.raises(ConfigError, match=r"take\.csv: unknown headset convention 'vive'"):
        read_headset_log(csv_path)
    jsonl_path = tmp_path / "take.jsonl"
    jsonl_path.write_text(
        '{"format": "hmdlib-headset-log", "convention": "vive"}\n'
        '{"time": 0, "head": {"position": [0, 1.6, 0], "quaternion": [0, 0, 0, 1]}}\n'
    )
    with pytest.raises(ConfigError, match=r"take\.jsonl: unknown headset convention 'vive'"):
        read_headset_log(jsonl_path)


def test_a_byte_order_mark_is_not_part_of_the_first_line(tmp_path):
    """A CSV saved by a spreadsheet starts with U+FEFF: the '# convention' line (or the header) is still read."""
    text = EXAMPLE.read_text()
    without_comments = "\n".join(text.splitlines()[2:]) + "\n"  # the column header first
    for body, convention in ((text, "unity"), (without_comments, None)):
        path = tmp_path / "bom.csv"
        path.write_bytes(b"\xef\xbb\xbf" + body.encode())
        log = read_headset_log(path)
        assert log.num_samples == 73 and log.convention == convention
    path = tmp_path / "bom.jsonl"
    path.write_bytes(b"\xef\xbb\xbf" + b'{"format": "hmdlib-headset-log", "convention": "unity"}\n'
                     b'{"time": 0, "head": {"position": [0, 1.6, 0], "quaternion": [0, 0, 0, 1]}}\n')  # fmt: skip
    assert read_headset_log(path).convention == "unity"


def test_a_column_given_twice_is_an_error(tmp_path):
    """Two 'head_px' columns: which one is the head? An error, not the first one silently."""
    header = ",".join(CSV_COLUMNS) + ",head_px"
    path = tmp_path / "twice.csv"
    path.write_text("# convention: unity\n" + header + "\n" + _row(0.0) + ",5.0\n")
    with pytest.raises(HeadsetInputError, match=r"twice\.csv: the header has the columns \['head_px'\] more"):
        read_headset_log(path)


def test_unknown_keys_and_columns_are_named(tmp_path):
    """A misspelled tracker ("lefthand") was read as a lost left hand, a misspelled "vaild": false as tracked,
    an extra CSV column dropped: now each is an error naming the file, line and key."""
    head = '"head": {"position": [0, 1.6, 0], "quaternion": [0, 0, 0, 1]}'
    hand = '{"position": [0.2, 1, 0], "quaternion": [0, 0, 0, 1]}'
    first = '{"format": "hmdlib-headset-log", "convention": "openxr"}\n'
    ok = _write(tmp_path, first + f'{{"time": 0, {head}, "left": {hand}, "right": null}}\n', "ok.jsonl")
    assert read_headset_log(ok).valid.tolist() == [[True, True, False]]
    cases = [
        (first + f'{{"time": 0, {head}, "lefthand": {hand}}}\n', r":2: unknown key 'lefthand' in a sample"),
        (
            first + f'{{"time": 0, {head}, "left": {{"position": [0, 1, 0], "quaternion": [0, 0, 0, 1], '
            '"vaild": false}}\n',
            r":2: unknown key 'vaild' in left; the known keys are position, quaternion, valid",
        ),
        (
            '{"format": "hmdlib-headset-log", "conventoin": "unity"}\n',
            r":1: unknown key 'conventoin' in the header",
        ),
    ]
    for text, message in cases:
        with pytest.raises(HeadsetInputError, match=r"bad\.jsonl" + message):
            read_headset_log(_write(tmp_path, text, "bad.jsonl"))
    with pytest.raises(HeadsetInputError, match=r"the known keys are time, head, left, right"):
        read_headset_log(_write(tmp_path, cases[0][0], "bad.jsonl"))
    path = _write(tmp_path, ",".join(CSV_COLUMNS) + ",frame\n" + _row(0.0) + ",7\n")
    with pytest.raises(HeadsetInputError, match=r"bad\.csv: the header has unknown columns \['frame'\]"):
        read_headset_log(path)


def test_a_trailing_comma_is_an_empty_column_not_an_unknown_one(tmp_path):
    path = _write(tmp_path, ",".join(CSV_COLUMNS) + ",\n" + _row(0.0) + ",\n", "trailing.csv")
    assert read_headset_log(path).num_samples == 1
    path = _write(tmp_path, ",".join(CSV_COLUMNS) + ",\n" + _row(0.0) + ",7\n", "valued.csv")
    with pytest.raises(HeadsetInputError, match=r"valued\.csv:2: a value under a column without a name"):
        read_headset_log(path)
