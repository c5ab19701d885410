"""hmdlib.atomic_write: the one writer of files, and its all-or-nothing behaviour."""

from __future__ import annotations

import json
import math

import pytest
import torch

from hmdlib.atomic_write import atomic_open, atomic_write_bytes, atomic_write_json, atomic_write_text


def test_writes_bytes_text_and_json_creating_folders(tmp_path):
    p = atomic_write_bytes(tmp_path / "a" / "b" / "x.bin", b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    t = atomic_write_text(tmp_path / "t.csv", "a,b\r\n1,é\n")
    assert t.read_bytes() == "a,b\r\n1,é\n".encode()  # as given: no newline translation, UTF-8
    j = atomic_write_json(tmp_path / "r.json", {"b": 1, "a": [math.nan]}, indent=1)
    assert j.read_text() == json.dumps({"b": 1, "a": [math.nan]}, indent=1) + "\n"
    assert list(json.loads(atomic_write_json(j, {"b": 1, "a": 2}, sort_keys=True).read_text())) == ["a", "b"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a", "r.json", "t.csv"]  # no temporary left


def test_an_error_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_open(path) as fh:
        fh.write(b"half of the new")
        raise RuntimeError("boom")
    assert path.read_bytes() == b"old"
    assert [f.name for f in tmp_path.iterdir()] == ["checkpoint.pt"]
    with pytest.raises(TypeError):
        atomic_write_json(path, {"x": object()})  # not JSON: nothing is written
    assert path.read_bytes() == b"old" and len(list(tmp_path.iterdir())) == 1
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(path, "a"):
            pass


def test_torch_save_through_atomic_open(tmp_path):
    with atomic_open(tmp_path / "w.pt") as fh:
        torch.save({"w": torch.arange(3)}, fh)
    assert torch.equal(torch.load(tmp_path / "w.pt", weights_only=True)["w"], torch.arange(3))


def test_permissions_as_open_would_give_them_or_those_of_the_file_replaced(tmp_path):
    import os
    import stat

    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # what open() creates under this process's umask
    new = atomic_write_text(tmp_path / "new.txt", "x")
    assert stat.S_IMODE(new.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    os.chmod(new, 0o640)
    atomic_write_text(new, "y")
    assert stat.S_IMODE(new.stat().st_mode) == 0o640
