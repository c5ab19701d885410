"""``hmd data``: synthetic, import, stats, plot through the dispatcher, with a fake generator (fast)."""

import json
import sys
import types

import pytest

from hmdlib.cli import main
from tests.data._toy_motion import toy_dataset


@pytest.fixture
def fake_generator(monkeypatch):
    module = types.ModuleType("hmdlib.data.synthetic")

    def generate_dataset(minutes=30.0, seed=0, fps=30.0, sequence_seconds=(20, 60)):
        return toy_dataset(
            [100 + 10 * i for i in range(max(3, int(minutes * 4)))], dataset="synthetic", seed=seed
        )

    module.generate_dataset = generate_dataset
    monkeypatch.setitem(sys.modules, "hmdlib.data.synthetic", module)


def test_synthetic_builds_then_loads(tmp_path, fake_generator, capsys):
    args = ["data", "synthetic", "--minutes", "2", "--seed", "1", "--cache-dir", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "built" in out and "synthetic" in out and "windows tr/va/te" in out and str(tmp_path) in out
    assert main(args) == 0
    assert "loaded from cache" in capsys.readouterr().out
    assert main(args + ["--frame", "headset"]) == 0
    assert "frame=headset" in capsys.readouterr().out


def test_stats_json_matches_manifest(tmp_path, fake_generator, capsys):
    assert main(["data", "stats", "--minutes", "2", "--cache-dir", str(tmp_path), "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    total = counts["total"]
    assert total["sequences_in"] == 8 and sum(total["sequences"].values()) == 8
    assert total["windows"]["train"] > 0 and set(counts) == {"synthetic", "total"}


def test_plot_writes_png(tmp_path, fake_generator, capsys):
    out = tmp_path / "figs" / "seq.png"
    args = [
        "data",
        "plot",
        "--minutes",
        "1",
        "--cache-dir",
        str(tmp_path),
        "--split",
        "test",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "wrote" in capsys.readouterr().out
    assert main(args[:-2] + ["--sequence", "nope", "--out", str(out)]) == 2
    assert "--sequence" in capsys.readouterr().err


def test_bad_input_exits_with_message(tmp_path, capsys):
    assert main(["data", "import", str(tmp_path / "missing"), "--cache-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["data", "synthetic", "--frame", "camera"])
    assert "invalid choice" in capsys.readouterr().err


def test_import_names_every_dropped_clip_and_every_skipped_file(tmp_path, capsys):
    """hmd data import of a folder: each clip shorter than L_test and each file that cannot be read is named
    in the output (with its length or reason), not only counted; from the cache too."""
    from tests.data._bvh_synth import smpl_bvh
    from tests.data.test_amass import write_amass

    folder = tmp_path / "clips"
    folder.mkdir()
    write_amass(folder / "long.npz", T=400, fps=120.0)
    write_amass(folder / "short.npz", T=100, fps=120.0, seed=2)  # 25 frames at 30 Hz
    smpl_bvh(folder / "tiny.bvh", num_frames=5)  # no joint map fits: skipped, named
    (folder / "dup.bvh").write_text(
        (folder / "tiny.bvh").read_text().replace("JOINT left_hip", "JOINT pelvis")
    )
    args = ["data", "import", str(folder), "--cache-dir", str(tmp_path / "cache"), "--workers", "1"]
    for origin in ("built", "loaded from cache"):
        assert main(args) == 0
        out = capsys.readouterr().out
        assert origin in out
        assert (
            f"note: dropped {folder / 'short.npz'} (short): 25 frames at 30 Hz (~100 at 120 Hz in the source)"
            in out
        )
        assert "skipped 2 file(s):" in out
        assert f"{folder / 'dup.bvh'}: MotionDataError: {folder / 'dup.bvh'}: line " in out
        assert "joint name 'pelvis' repeats (first on line 2)" in out
        assert f"{folder / 'tiny.bvh'}: MotionDataError" in out and "no joint map fits" in out
