"""Every malformed input raises MotionDataError naming the file and the problem, or is a reported skip."""

import io

import numpy as np
import pytest
import torch

from hmdlib.data.amass import load_amass_npz
from hmdlib.data.bvh import load_bvh, parse_bvh
from hmdlib.data.datasets import load_source, prepare_real
from hmdlib.data.sources import import_directory
from hmdlib.errors import MotionDataError, ShortClipError
from tests.data._bvh_synth import smpl_bvh, tiny_bvh_text
from tests.data.test_amass import write_amass

GOOD = tiny_bvh_text(3)


@pytest.mark.parametrize(
    "text, message",
    [
        (GOOD[: GOOD.index("JOINT Spine") + 8], "no MOTION section"),
        (
            GOOD.replace("Frames: 3", "Frames: 9"),
            "truncated: header says 9 frames (line 17), the MOTION section has 3",
        ),
        (
            GOOD.replace("Frames: 3", "Frames: 2"),
            "header says 2 frames (line 17), the MOTION section has 3 lines",
        ),
        (GOOD.replace("}\n}\nMOTION", "}\nMOTION"), "unclosed"),
        ("\x00\x17garbage\xffMOTION\n", "not a BVH file"),
        ("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n}\nMOTION\n", "non-numeric token '}' in OFFSET"),
        (
            GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 0 0 0 0 10 0", 1),
            "line 19: inconsistent channel count: 8 values, the hierarchy declares 9 channels",
        ),
        (GOOD.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"), "CHANNELS 4 lists"),
        (
            GOOD.replace(
                "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Zrotation"
            ),
            "line 9: joint Spine: CHANNELS Zrotation Xrotation Zrotation repeats a channel",
        ),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 abc 0 0 0 10 0 0", 1), "line 19: non-numeric token 'abc'"),
        (
            GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 nan 0 0 0 10 0 0", 1),
            "line 19: NaN or inf in the MOTION data ('nan' at frame 0, joint Hips Zposition)",
        ),
        (GOOD.replace("0 90 0 0 0 0 10 0 0", "0 90 0 0 0 0 10 0 inf", 1), "line 19: NaN or inf"),
        (
            GOOD.replace("0 90 0 0 0 0 10 0 0\n", "0 90 0 0 0 0 10 0 0\n0 0 0 0 1e30 0 10 0 0\n", 1).replace(
                "Frames: 3", "Frames: 4"
            ),
            "line 20: 1e30 degrees at frame 1, joint Hips Xrotation is beyond 100000 (MAX_ANGLE_DEGREES",
        ),
        (
            GOOD.replace("OFFSET 0 10 0", "OFFSET 0 1e9 0"),
            "line 8: OFFSET of joint Spine value 1e9 is beyond",
        ),
        # repeated joint names: the pelvis would be read from the wrong joint
        (GOOD.replace("JOINT Spine", "JOINT Hips"), "line 6: joint name 'Hips' repeats (first on line 2)"),
        (GOOD.replace("    OFFSET 0 10 0\n", ""), "line 13: joint Spine (line 6) has no OFFSET"),
        (
            GOOD.replace("    CHANNELS 3 Zrotation Xrotation Yrotation\n", ""),
            "line 13: joint Spine (line 6) has no CHANNELS",
        ),
        (
            GOOD.replace("    OFFSET 0 10 0\n", "    OFFSET 0 10 0\n    OFFSET 0 10 0\n"),
            "line 9: joint Spine: a second OFFSET",
        ),
        (
            GOOD.replace("  JOINT Spine\n", "  JOINT Spine\n  JOINT Chest\n"),
            "line 6: JOINT Spine must be followed by '{', got 'JOINT' on line 7",
        ),
        (GOOD.replace("JOINT Spine", "JOINT"), "line 6: JOINT without a name (followed by '{')"),
        (GOOD.replace("    End Site\n", ""), "line 10: unexpected token '{'"),
        (GOOD[:-1], "line 21: truncated: the file ends inside its last line (frame 2) without a line break"),
        (GOOD[:-1] + "5", "line 21: truncated: the file ends inside its last line"),  # 0 -> 05: cut?
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: 0"), "frame time must be positive"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: -0.1"), "frame time must be positive"),
        (
            GOOD.replace("Frame Time: 0.0333333\n", ""),
            "line 16: MOTION section lacks 'Frames:' and 'Frame Time:'",
        ),
        (GOOD.replace("MOTION\n", "MOTION 3\n"), "line 16: unexpected '3' after MOTION"),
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
        ({"mocap_framerate": np.array(0.0)}, "'mocap_framerate': frame rate (fps) must be a number of Hz"),
        ({"mocap_framerate": np.array(-30.0)}, "'mocap_framerate': frame rate (fps) must be a number of Hz"),
        ({"mocap_framerate": np.array(np.nan)}, "'mocap_framerate': frame rate (fps) must be a number of Hz"),
        ({"mocap_framerate": np.array(1e9)}, "in [20, 2000], got 1000000000.0"),
        ({"mocap_framerate": np.array(5.0)}, "in [20, 2000], got 5.0"),
        (
            {"mocap_framerate": np.array([120.0, 120.0])},
            "'mocap_framerate' must be one number, got shape [2]",
        ),
        ({"mocap_framerate": np.array("120")}, "'mocap_framerate' must hold real numbers, got dtype <U3"),
        ({"poses": np.full((8, 156), "0.1")}, "'poses' must hold real numbers, got dtype <U3"),
        (
            {"poses": np.zeros((8, 156), dtype=complex)},
            "'poses' must hold real numbers, got dtype complex128",
        ),
        ({"trans": np.zeros((8, 3), dtype=bool)}, "'trans' must hold real numbers, got dtype bool"),
        ({"trans": np.array([None] * 8, dtype=object)}, "'trans' holds Python objects (a pickled array)"),
        (
            {"poses": np.full((8, 156), 1e30)},
            "axis-angle norm 1.732e+30 rad at frame 0, above MAX_ROTATION_ANGLE",
        ),
        ({"trans": np.full((8, 3), -1e30)}, "beyond MAX_TRANSLATION = 10000 m"),
        ({"poses": np.zeros((8, 100))}, "'poses' must have shape [T, W]"),
        ({"poses": np.zeros(156)}, "'poses' must have shape [T, W]"),
        ({"trans": np.zeros((7, 3))}, "'trans' must have shape (8, 3)"),
        ({"poses": np.full((8, 156), np.nan)}, "NaN or inf in 'poses' (8 frames, first 0)"),
        ({"trans": np.full((8, 3), np.inf)}, "NaN or inf in 'trans' (8 frames, first 0)"),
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
    with pytest.raises(MotionDataError, match="not a valid .npz: truncated or damaged zip archive"):
        load_amass_npz(path)


def _npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "content, message",
    [
        # random bytes: numpy's own error advised loading the file "unsafely" with allow_pickle
        (
            np.random.default_rng(0).bytes(500),
            "not a valid .npz (a .npz is a zip archive; this file starts with",
        ),
        (b"", "empty file (0 bytes): not a valid .npz"),
        (b"PK", "truncated: 2 bytes"),
        (_npz_bytes(), "empty .npz archive: it holds no arrays"),
        (_npz_bytes(poses=np.zeros((8, 156)))[:-30], "truncated or damaged zip archive"),
        (_npz_bytes(poses=np.zeros((8, 156)))[:200], "truncated or damaged zip archive"),
        (b"\x93NUMPY\x01\x00" + b" " * 100, "a single .npy array, not a valid .npz"),
    ],
    ids=["random", "empty-file", "two-bytes", "empty-archive", "cut-end", "cut-middle", "npy"],
)
def test_npz_that_is_not_a_valid_archive_is_named_as_such(tmp_path, content, message):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    with pytest.raises(MotionDataError) as err:
        load_amass_npz(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)
    assert "allow_pickle" not in str(err.value) and "unsafe" not in str(err.value)


def test_npz_damaged_inside_names_the_key(tmp_path):
    """A flipped byte in a member's data fails its zip CRC: the error names the member's key."""
    raw = bytearray(
        _npz_bytes(poses=np.zeros((8, 156)), trans=np.zeros((8, 3)), mocap_framerate=np.array(30.0))
    )
    raw[raw.index(b"poses.npy") + 300] ^= 0xFF  # inside the poses array
    path = tmp_path / "flipped.npz"
    path.write_bytes(bytes(raw))
    with pytest.raises(
        MotionDataError, match=r"'poses': damaged or truncated data in the archive \(BadZipFile"
    ):
        load_amass_npz(path)


def test_unreadable_npz_paths(tmp_path):
    with pytest.raises(MotionDataError, match="absent.npz: cannot read"):
        load_amass_npz(tmp_path / "absent.npz")
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(MotionDataError, match="folder.npz: cannot read"):
        load_amass_npz(tmp_path / "folder.npz")


def test_damage_in_keys_that_are_not_read_is_harmless(tmp_path):
    """NaN in the hands' poses (columns 66+) or an object array in 'gender' do not touch the body."""
    raw = write_amass(tmp_path / "good.npz")
    poses = raw["poses"].copy()
    poses[:, 70] = np.nan
    write_amass(tmp_path / "hands.npz", poses=poses, gender=np.array([None], dtype=object))
    a, b = load_amass_npz(tmp_path / "good.npz"), load_amass_npz(tmp_path / "hands.npz")
    assert torch.equal(a.local_rotations, b.local_rotations) and torch.equal(a.root_position, b.root_position)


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


# -- clips shorter than the test window, frame rates: load_source and folder imports name each file ---------
def test_load_source_names_a_clip_shorter_than_the_test_window(tmp_path):
    write_amass(tmp_path / "short.npz", T=200, fps=120.0)  # 50 frames at 30 Hz
    with pytest.raises(ShortClipError) as err:
        load_source(tmp_path / "short.npz")
    assert isinstance(err.value, MotionDataError) and err.value.sequence.num_frames == 50
    assert str(err.value) == (
        f"{tmp_path / 'short.npz'}: 50 frames at 30 Hz (~200 at 120 Hz in the source), shorter than "
        "L_test = 64 frames (the shortest clip the preprocessing keeps)"
    )
    assert load_source(tmp_path / "short.npz", min_frames=None).num_frames == 50
    assert load_source(tmp_path / "short.npz", min_frames=16).num_frames == 50
    write_amass(tmp_path / "kit.npz", T=300, fps=100.0)  # KIT's rate: interpolated to exactly 30 Hz
    seq = load_source(tmp_path / "kit.npz")
    assert seq.fps == 30.0 and seq.num_frames == 90 and seq.provenance.source_fps == 100.0
    assert load_source(tmp_path / "kit.npz", target_fps=None).fps == 100.0
    write_amass(tmp_path / "slow.npz", T=300, fps=12.0)
    with pytest.raises(MotionDataError, match=r"slow.npz: 'mocap_framerate': frame rate \(fps\) must be"):
        load_source(tmp_path / "slow.npz")


def test_folder_import_names_every_dropped_clip_and_keeps_rates_true(tmp_path):
    write_amass(tmp_path / "long.npz", T=400, fps=120.0)
    write_amass(tmp_path / "kit.npz", T=400, fps=100.0, seed=1)
    write_amass(tmp_path / "short_a.npz", T=100, fps=120.0, seed=2)  # 25 frames at 30 Hz
    write_amass(tmp_path / "short_b.npz", T=60, fps=30.0, seed=3)
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    data = prepare_real(tmp_path, use_cache=False)
    m = data.manifest
    assert sorted(r["name"] for r in m["sequences"]) == ["kit", "long"]
    assert data.train.fps == 30.0 and {r["fps"] for r in m["sequences"]} == {30.0}
    kit = next(r for r in m["sequences"] if r["name"] == "kit")
    assert kit["downsample"] is None and kit["resampled"] == "interpolated 100 -> 30 Hz (slerp, linear root)"
    assert kit["source_fps"] == 100.0 and kit["frames"] == 120
    assert m["counts"]["amass"]["dropped_short"] == 2
    assert sorted(d["source"] for d in m["dropped"]) == [
        str(tmp_path / "short_a.npz"),
        str(tmp_path / "short_b.npz"),
    ]
    notes = [entry for entry in m["log"] if entry.startswith("dropped ")]
    assert notes == [
        f"dropped {tmp_path / 'short_a.npz'} (short_a): 25 frames at 30 Hz (~100 at 120 Hz in the source), "
        "shorter than L_test = 64 frames (the shortest clip the preprocessing keeps)",
        f"dropped {tmp_path / 'short_b.npz'} (short_b): 60 frames at 30 Hz, shorter than L_test = 64 frames "
        "(the shortest clip the preprocessing keeps)",
    ]
    assert [s["path"] for s in m["skipped"]] == [str(tmp_path / "junk.npz")]
    assert "not a valid .npz" in m["skipped"][0]["reason"]
    for name in ("long.npz", "kit.npz"):
        (tmp_path / name).unlink()
    with pytest.raises(MotionDataError) as err:  # nothing long enough: each clip named, not a count
        prepare_real(tmp_path, use_cache=False)
    assert f"{tmp_path / 'short_a.npz'} (short_a): 25 frames" in str(err.value)
    assert f"{tmp_path / 'short_b.npz'} (short_b): 60 frames" in str(err.value)


def test_directory_import_applies_the_frame_rate_rule_to_bvh_too(tmp_path, monkeypatch):
    """A BVH whose frame time gives 5 Hz (a corrupt header) is skipped with the rule's reason, not imported."""
    import hmdlib.data.sources as sources
    from tests.data._toy_motion import toy_sequence

    monkeypatch.setattr(
        sources, "load_bvh", lambda path, **kw: toy_sequence(100, fps=5.0 if "slow" in path.name else 30.0)
    )
    for name in ("slow.bvh", "good.bvh"):
        (tmp_path / name).write_text("stand-in: load_bvh is replaced")
    report = import_directory(tmp_path)
    assert [s.fps for s in report.sequences] == [30.0]
    assert report.skipped == [
        (str(tmp_path / "slow.bvh"), "frame rate (fps) must be a number of Hz in [20, 2000], got 5.0")
    ]
