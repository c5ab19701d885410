"""Every malformed input raises MotionDataError naming the file and the problem, or is a reported skip."""

import numpy as np
import pytest
import torch

from hmdlib.data.amass import load_amass_npz
from hmdlib.data.bvh import load_bvh, parse_bvh
from hmdlib.data.sources import import_directory
from hmdlib.errors import MotionDataError
from tests.data._bvh_synth import smpl_bvh, tiny_bvh_text
from tests.data.test_amass import write_amass

GOOD = tiny_bvh_text(3)


@pytest.mark.parametrize(
    "text, message",
    [
        (GOOD[: GOOD.index("JOINT Spine") + 8], "no MOTION section"),
        (GOOD.replace("Frames: 3", "Frames: 9"), "truncated: header says 9 frames"),
        (GOOD.replace("}\n}\nMOTION", "}\nMOTION"), "unclosed"),
        ("\x00\x17garbage\xffMOTION\n", "not a BVH file"),
        ("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n}\nMOTION\n", "non-numeric token '}' in OFFSET"),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 0 0 0 0 10 0", 1), "inconsistent channel count"),
        (GOOD.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"), "CHANNELS 4 lists"),
        (
            GOOD.replace(
                "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Zrotation"
            ),
            "not 3 distinct",
        ),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 abc 0 0 0 10 0 0", 1), "non-numeric token 'abc'"),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 nan 0 0 0 10 0 0", 1), "NaN or inf"),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 inf 0 0 0 10 0 0", 1), "NaN or inf"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: 0"), "frame time must be positive"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: -0.1"), "frame time must be positive"),
        (GOOD.replace("Frame Time: 0.0333333\n", ""), "lacks 'Frames:' and 'Frame Time:'"),
        (GOOD.replace("Frames: 3", "Frames: 0"), "no frames"),
    ],
)
def test_bad_bvh(tmp_path, text, message):
    path = tmp_path / "bad.bvh"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(MotionDataError, match=str(path)) as err:
        load_bvh(path)
    assert message in str(err.value)


def test_missing_bvh_file(tmp_path):
    with pytest.raises(MotionDataError, match="cannot read"):
        parse_bvh(tmp_path / "absent.bvh")


def test_unknown_skeleton(tmp_path):
    path = tmp_path / "two_joints.bvh"
    path.write_text(GOOD)
    parse_bvh(path)  # parses fine ...
    with pytest.raises(MotionDataError, match="unknown skeleton: no joint map fits"):
        load_bvh(path)  # ... but no joint map fits
    smpl, _, _ = smpl_bvh(tmp_path / "smpl.bvh", num_frames=2)
    with pytest.raises(MotionDataError, match="closest 'bandai' lacks"):
        load_bvh(smpl, skeleton_map="bandai")
    with pytest.raises(MotionDataError, match="unknown skeleton_map 'mixamo'"):
        load_bvh(smpl, skeleton_map="mixamo")


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"poses": None}, "missing key(s) ['poses']"),
        ({"trans": None}, "missing key(s) ['trans']"),
        ({"mocap_framerate": None}, "missing frame rate"),
        ({"mocap_framerate": np.array(0.0)}, "must be one positive finite number"),
        ({"mocap_framerate": np.array(-30.0)}, "must be one positive finite number"),
        ({"mocap_framerate": np.array(np.nan)}, "must be one positive finite number"),
        ({"poses": np.zeros((8, 100))}, "'poses' must have shape [T, W]"),
        ({"poses": np.zeros(156)}, "'poses' must have shape [T, W]"),
        ({"trans": np.zeros((7, 3))}, "'trans' must have shape (8, 3)"),
        ({"poses": np.full((8, 156), np.nan)}, "NaN or inf"),
        ({"trans": np.full((8, 3), np.inf)}, "NaN or inf"),
        ({"poses": np.zeros((0, 156)), "trans": np.zeros((0, 3))}, "no frames"),
    ],
)
def test_bad_npz(tmp_path, overrides, message):
    path = tmp_path / "bad.npz"
    write_amass(path, **overrides)
    with pytest.raises(MotionDataError, match=str(path)) as err:
        load_amass_npz(path)
    assert message in str(err.value)


def test_npz_that_is_not_a_zip(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(MotionDataError, match="cannot read as .npz"):
        load_amass_npz(path)


def test_directory_import_counts_and_reports_skips(tmp_path):
    smpl_bvh(tmp_path / "smpl.bvh", num_frames=2)  # unknown skeleton for the built-in maps
    (tmp_path / "truncated.bvh").write_text(GOOD[:200])
    write_amass(tmp_path / "good.npz")
    write_amass(tmp_path / "wide.npz", poses=np.zeros((8, 99)))
    (tmp_path / "notes.txt").write_text("ignored: not a motion file")
    report = import_directory(tmp_path)
    assert [s.name for s in report.sequences] == ["good"]
    assert len(report.skipped) == 3
    reasons = dict(report.skipped)
    assert "no joint map fits" in reasons[str(tmp_path / "smpl.bvh")]
    assert "no MOTION section" in reasons[str(tmp_path / "truncated.bvh")]
    assert "must have shape [T, W]" in reasons[str(tmp_path / "wide.npz")]
    assert "skipped 3" in report.summary()
    with pytest.raises(MotionDataError, match="no joint map fits|no MOTION"):
        import_directory(tmp_path, strict=True)


def test_directory_import_in_two_processes_gives_the_same_report(tmp_path):
    smpl_bvh(tmp_path / "smpl.bvh", num_frames=2)
    (tmp_path / "truncated.bvh").write_text(GOOD[:200])
    for k in range(3):
        write_amass(tmp_path / f"good{k}.npz")
    one, two = import_directory(tmp_path), import_directory(tmp_path, workers=2)
    assert one.skipped == two.skipped and [s.name for s in one.sequences] == [s.name for s in two.sequences]
    for a, b in zip(one.sequences, two.sequences, strict=True):
        assert torch.equal(a.local_rotations, b.local_rotations) and torch.equal(
            a.root_position, b.root_position
        )
        assert a.provenance == b.provenance


def test_directory_import_bad_arguments(tmp_path):
    with pytest.raises(MotionDataError, match="workers must be"):
        import_directory(tmp_path, workers=0)
    with pytest.raises(MotionDataError, match="torso must be"):
        load_bvh(smpl_bvh(tmp_path / "s.bvh", num_frames=2)[0], torso="straight")
    with pytest.raises(MotionDataError, match="not a directory"):
        import_directory(tmp_path / "absent")
    with pytest.raises(MotionDataError, match="unknown layout"):
        import_directory(tmp_path, layout="weird")
    with pytest.raises(MotionDataError, match="needs layout='amass'"):
        import_directory(tmp_path, layout="flat", datasets=["KIT"])
