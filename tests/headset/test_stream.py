"""From a device log to a body: conversion + offsets + resampling + calibration against the motion that
made the log, the hold policy, BVH export read back by hmdlib's reader, and ``hmd stream`` end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hmdlib.cli import main
from hmdlib.data.preprocess import canonical_transform_from_reference, heading_angle
from hmdlib.headset import (
    Calibration,
    HeadsetInputError,
    LiveHeadset,
    device_log_from_motion,
    headset_input,
    hold_last_valid,
    read_headset_log,
    stream_bodies,
    write_bvh,
    write_headset_log,
)
from hmdlib.headset.export import bvh_round_trip_error, read_bvh_joints
from hmdlib.skeleton import HEAD_AND_HANDS, forward_kinematics
from tests.conftest import ROOT

F64 = torch.float64


def _truth(sequence, frames: int) -> torch.Tensor:
    """The sequence's head and wrists at 30 Hz (it is made at 120 Hz)."""
    return sequence.global_poses().double()[::4][:frames, list(HEAD_AND_HANDS)]


def test_a_unity_log_gives_back_the_motion(unity_log):
    log, sequence = unity_log
    frames = headset_input(log)
    assert frames.convention == "unity" and frames.repeated_samples == 1
    assert frames.num_frames == 75  # 2.5 s at 30 Hz, from the first sample to the last
    truth = _truth(sequence, frames.num_frames)
    # up to the start heading and ground origin that the calibration chooses: the same poses
    a = canonical_transform_from_reference(frames.poses[0, 0]) @ frames.poses
    b = canonical_transform_from_reference(truth[0, 0]) @ truth
    err = (a[..., :3, 3] - b[..., :3, 3]).norm(dim=-1)
    valid = frames.valid
    assert err[valid].max() < 0.004  # m: jitter + two interpolations
    rot = torch.linalg.matrix_norm(a[..., :3, :3] - b[..., :3, :3])
    assert rot[valid].max() < 0.02
    # heights kept (floor at 0 in the device), facing +Z at the start
    assert (frames.poses[..., 1, 3] - truth[..., 1, 3])[valid].abs().max() < 0.004
    psi = heading_angle(frames.poses[frames.times <= 0.5, 0, :3, :3])  # the calibration's first 0.5 s
    assert abs(math.atan2(psi.sin().mean().item(), psi.cos().mean().item())) < 1e-9
    # the left controller was lost from 0.8 to 1.2 s: those frames hold its last valid pose
    lost = ~valid[:, 1]
    assert 10 <= int(lost.sum()) <= 14 and valid[:, [0, 2]].all()
    first = int(torch.nonzero(lost)[0, 0])
    assert torch.equal(frames.poses[lost, 1], frames.poses[first - 1, 1].expand(int(lost.sum()), 4, 4))
    assert torch.equal(frames.held, ~valid)


@pytest.mark.parametrize("convention", ["openxr", "hmdlib"])
def test_every_convention_gives_the_same_input(unity_log, convention):
    _, sequence = unity_log
    ref = headset_input(device_log_from_motion(sequence, "unity", seed=1))
    other = headset_input(device_log_from_motion(sequence, convention, seed=1))
    assert torch.allclose(other.poses, ref.poses, atol=1e-9)


def test_floor_and_head_height():
    from hmdlib.data.synthetic import generate_sequence

    sequence = generate_sequence(1.0, 5, fps=120.0, activities=["stand"])
    # a LOCAL space: the device origin at eye level, the floor 1.6 m below it
    log = device_log_from_motion(sequence, "openxr", device_origin=(0.0, 1.6, 0.0), dropouts=(), seed=2)
    truth = _truth(sequence, 30)
    head_y = truth[:15, 0, 1, 3].mean().item()
    by_floor = headset_input(log, floor_height=-1.6)
    assert (by_floor.poses[..., 1, 3] - truth[..., 1, 3]).abs().max() < 0.003
    by_height = headset_input(log, head_height=head_y)
    assert torch.allclose(by_height.poses, by_floor.poses, atol=1e-3)  # the head height of 15 vs 16 frames
    fixed = headset_input(log, calibration=Calibration(floor_height=-1.6))
    assert (fixed.poses[..., 1, 3] - truth[..., 1, 3]).abs().max() < 0.003


def test_hold_policy_and_head_loss():
    poses = torch.eye(4, dtype=F64).repeat(30, 3, 1, 1)
    poses[:, :, 0, 3] = torch.arange(30, dtype=F64)[:, None]
    valid = torch.ones(30, 3, dtype=torch.bool)
    valid[:3, 2] = False  # right hand not yet tracked: its first valid pose
    valid[10:20, 1] = False  # left hand lost for 1/3 s: its last valid pose
    valid[5:12, 0] = False  # head lost for 7 frames = 0.23 s: held
    out, held = hold_last_valid(poses, valid, 30.0)
    assert out[:3, 2, 0, 3].tolist() == [3.0] * 3
    assert out[10:20, 1, 0, 3].tolist() == [9.0] * 10
    assert out[5:12, 0, 0, 3].tolist() == [4.0] * 7
    assert torch.equal(held, ~valid)
    valid[5:14, 0] = False  # 9 frames = 0.3 s > 0.25 s
    with pytest.raises(HeadsetInputError, match=r"the head is lost for 0\.30 s"):
        hold_last_valid(poses, valid, 30.0)
    valid[:, 0] = True
    valid[:, 1] = False
    with pytest.raises(HeadsetInputError, match="the left hand is never tracked"):
        hold_last_valid(poses, valid, 30.0)


@pytest.mark.parametrize("units, order", [("m", "ZXY"), ("cm", "ZYX")])
def test_bvh_round_trip_through_hmdlibs_reader(tmp_path, units, order):
    g = torch.Generator().manual_seed(0)
    from hmdlib.geometry import so3

    local = so3.exp(0.8 * torch.randn(12, 22, 3, generator=g, dtype=F64))
    root = torch.randn(12, 3, generator=g, dtype=F64) + torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    poses = forward_kinematics(local, root)
    path = write_bvh(tmp_path / "body.bvh", poses, 30.0, units=units, order=order)
    position, angle = bvh_round_trip_error(path, poses, units)
    assert position < 1e-5 and angle < 1e-5
    R, p = read_bvh_joints(path, units)
    assert p.shape == (12, 22, 3)
    from hmdlib.data.bvh_parser import parse_bvh

    data = parse_bvh(path)
    assert data.fps == 30.0 and data.skeleton.names[0] == "pelvis"


def test_stream_bodies_and_the_cli(unity_log, tiny_checkpoint, tmp_path, capsys):
    log, _ = unity_log
    path, model = tiny_checkpoint
    frames = headset_input(log)
    bodies = stream_bodies(model, frames)
    assert bodies.shape == (frames.num_frames, 22, 4, 4) and torch.isfinite(bodies).all()
    assert torch.allclose(stream_bodies(model, frames, jit=True), bodies, atol=1e-4)
    log_path = write_headset_log(tmp_path / "take.jsonl", log)
    assert main([
        "stream", str(log_path), "--checkpoint", str(path), "--out", str(tmp_path / "out" / "take"),
    ]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "75 frames at 30 Hz" in printed and "left 1" in printed
    R, p = read_bvh_joints(tmp_path / "out" / "take.bvh")
    assert np.abs(p - bodies[..., :3, 3].numpy()).max() < 1e-4
    with np.load(tmp_path / "out" / "take.npz") as npz:
        assert str(npz["format"]) == "hmdlib-stream-v1" and npz["global_poses"].shape == (75, 22, 4, 4)
        assert npz["input_held"][:, 1].sum() == int(frames.held[:, 1].sum())
        assert np.abs(npz["joint_positions"] - bodies[..., :3, 3].numpy()).max() < 1e-5
        assert npz["times"].dtype == np.float64 and np.array_equal(npz["times"], frames.times.numpy())


def test_the_cli_on_the_example_log_and_its_errors(tiny_checkpoint, tmp_path, capsys):
    path, _ = tiny_checkpoint
    example = ROOT / "examples" / "headset_unity_90hz.csv"
    out = tmp_path / "example"
    assert (
        main(["stream", str(example), "--checkpoint", str(path), "--out", str(out), "--bvh-units", "cm"]) == 0
    )
    assert (tmp_path / "example.bvh").stat().st_size > 0
    offsets = tmp_path / "offsets.json"
    offsets.write_text('{"head": {"position": [0, -0.06, -0.1]}}')
    for extra in (["--no-offsets", "--head-height", "1.49"], ["--offsets", str(offsets), "--jit"]):
        assert main(["stream", str(example), "--checkpoint", str(path), "--out", str(out), *extra]) == 0
    assert (
        main(["stream", str(example), "--checkpoint", str(path), "--convention", "vive", "--out", str(out)])
        == 2
    )
    assert "unknown headset convention 'vive'" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    text = example.read_text().splitlines()
    lines = text[:5] + [text[6], text[5]] + text[7:]  # two samples swapped
    bad.write_text("\n".join(lines) + "\n")
    assert main(["stream", str(bad), "--checkpoint", str(path), "--out", str(out)]) == 2
    assert "timestamps go backwards" in capsys.readouterr().err
    assert read_headset_log(example).num_samples == 73


@pytest.mark.slow
def test_the_cli_with_a_shipped_course_model(tmp_path, capsys):
    """``hmd stream --model model2``: a shipped (pelvis-frame) course model, with the note that says so
    (about 2 minutes on the 2-core machine: the course world is built or read from the cache)."""
    example = ROOT / "examples" / "headset_unity_90hz.csv"
    assert main(["stream", str(example), "--model", "model2", "--out", str(tmp_path / "m2")]) == 0
    captured = capsys.readouterr()
    assert "trained in the pelvis frame" in captured.err
    assert "25 frames at 30 Hz" in captured.out
    R, p = read_bvh_joints(tmp_path / "m2.bvh")
    assert p.shape == (25, 22, 3) and np.isfinite(p).all()


@pytest.mark.parametrize("rate", [72.0, 120.0])
def test_other_device_rates(unity_log, rate):
    _, sequence = unity_log
    log = device_log_from_motion(sequence, "unity", rate=rate, jitter=0.3 / rate, seed=4)
    frames = headset_input(log)
    truth = _truth(sequence, frames.num_frames)
    a = canonical_transform_from_reference(frames.poses[0, 0]) @ frames.poses
    b = canonical_transform_from_reference(truth[0, 0]) @ truth
    err = (a[..., :3, 3] - b[..., :3, 3]).norm(dim=-1)
    assert err[frames.valid].max() < 0.004
    assert frames.num_frames == int(float(log.times[-1] - log.times[0]) * 30 + 1e-9) + 1  # 2.5 s: 75 or 76


def test_the_shipped_headset_model_streams_a_device_log_to_a_body():
    """course model2_headset (trained in the headset frame) from an OpenXR device log of unseen synthetic
    motion (90 Hz, jitter, a 2 s left-hand dropout held): within 3 cm MPJPE, where the pelvis-frame course
    models reach 7-10 cm (docs/headset.md); measured 1.8-2.6 cm over three 30 s sequences."""
    from hmdlib.course import course_model
    from hmdlib.data.synthetic import generate_sequence
    from hmdlib.skeleton import LEGS

    torch.set_num_threads(1)
    model = course_model("model2_headset")
    sequence = generate_sequence(
        20.0, 1000, fps=120.0
    )  # the seed of examples/headset_accuracy.py's first row
    truth = sequence.global_poses().double()[::4]
    log = device_log_from_motion(sequence, "openxr", dropouts=(("left", 8.0, 10.0),), seed=0)
    frames = headset_input(log)
    bodies = stream_bodies(model, frames, frame="headset")
    n = min(bodies.shape[0], truth.shape[0])
    a = canonical_transform_from_reference(frames.poses[0, 0]) @ bodies[:n]
    b = canonical_transform_from_reference(truth[0, 15]) @ truth[:n]
    err = (a[15:, :, :3, 3] - b[15:, :, :3, 3]).norm(dim=-1)  # from a full 16-frame history on
    assert err.mean() < 0.03, f"MPJPE {100 * err.mean():.2f} cm"
    assert err[:, list(LEGS)].mean() < 0.05


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"calibration_seconds": -1.0}, "calibration_seconds"),
        ({"calibration_seconds": math.nan}, "calibration_seconds"),
        ({"head_height": math.nan}, "head_height"),
        ({"floor_height": math.inf}, "floor_height"),
        ({"max_head_gap": -1.0}, "max_head_gap"),
    ],
)
def test_bad_calibration_arguments_are_named(unity_log, kwargs, named):
    """A negative calibration time or a NaN height gave a NaN calibration (every body NaN, an error from the
    model's step naming no argument); a negative max_head_gap an error about a loss of 0.00 s."""
    log, _ = unity_log
    with pytest.raises(HeadsetInputError, match=named):
        headset_input(log, **kwargs)
    with pytest.raises(HeadsetInputError, match=named):
        LiveHeadset("unity", **kwargs)
    with pytest.raises(HeadsetInputError, match="Calibration: yaw must be a finite number"):
        Calibration(yaw=math.nan)


def test_the_cli_leaves_no_output_behind_on_an_error(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    """A BVH that fails its read-back check, or an npz that cannot be written, leaves neither file (nor a
    temporary one) at the output path; a successful run leaves exactly the two."""
    import hmdlib.headset as headset

    path, _ = tiny_checkpoint
    example = ROOT / "examples" / "headset_unity_90hz.csv"
    out = tmp_path / "out"
    args = ["stream", str(example), "--checkpoint", str(path), "--out", str(out / "take")]
    with monkeypatch.context() as m:
        m.setattr(headset, "bvh_round_trip_error", lambda *a, **k: (0.002, 0.0))
        assert main(args) == 2
    assert "2.000 mm off" in capsys.readouterr().err
    assert not out.exists() or list(out.iterdir()) == []

    def no_npz(*a, **k):
        raise HeadsetInputError("npz: cannot write")

    with monkeypatch.context() as m:
        m.setattr(headset, "write_stream_npz", no_npz)
        assert main(args) == 2
    assert not out.exists() or list(out.iterdir()) == []
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["take.bvh", "take.npz"]
    capsys.readouterr()
    assert main([*args, "--calibration-seconds", "-1"]) == 2
    assert "calibration_seconds must be a finite number >= 0, got -1.0" in capsys.readouterr().err


def test_npz_times_keep_their_resolution_after_an_hour(tmp_path):
    """times were float32: 0.24 ms steps at t = 1 h, so frames 1/30 s apart came back 0.1 ms off."""
    from hmdlib.headset import write_stream_npz

    times = 3600.0 + torch.arange(3, dtype=F64) / 30
    path = write_stream_npz(
        tmp_path / "hour.npz", torch.eye(4, dtype=F64).repeat(3, 22, 1, 1), 30.0, times=times
    )
    with np.load(path) as npz:
        assert npz["times"].dtype == np.float64 and np.array_equal(npz["times"], times.numpy())


def test_another_frame_rate_is_refused(unity_log, tiny_checkpoint, tmp_path, capsys):
    """Every model is trained at 30 Hz (the preprocessing's TARGET_FPS): --fps 60 streamed the model at 60 Hz,
    a wrong body and exit status 0."""
    from hmdlib.errors import ConfigError

    log, _ = unity_log
    path, model = tiny_checkpoint
    with pytest.raises(ConfigError, match="the frames are at 60 Hz; the models are trained at 30 Hz"):
        stream_bodies(model, headset_input(log, fps=60.0))
    example = ROOT / "examples" / "headset_unity_90hz.csv"
    out = tmp_path / "take"
    assert main(["stream", str(example), "--checkpoint", str(path), "--out", str(out), "--fps", "60"]) == 2
    assert "--fps 60: the models are trained at 30 Hz" in capsys.readouterr().err
    assert not out.with_suffix(".bvh").exists() and not out.with_suffix(".npz").exists()
    assert main(["stream", str(example), "--checkpoint", str(path), "--out", str(out), "--fps", "30"]) == 0


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"floor_height": 0.0}, "floor_height given with a fixed calibration"),
        ({"head_height": 1.49}, "head_height given with a fixed calibration"),
        ({"calibration_seconds": 0.5}, "calibration_seconds given with a fixed calibration"),
        ({"floor_height": -1.6, "calibration_seconds": 1.0}, "calibration_seconds and floor_height given"),
    ],
)
def test_a_fixed_calibration_with_calibration_arguments_is_an_error(unity_log, kwargs, named):
    """With a Calibration, floor_height / head_height / calibration_seconds were ignored silently."""
    log, _ = unity_log
    with pytest.raises(HeadsetInputError, match=f"headset_input: {named}"):
        headset_input(log, calibration=Calibration(), **kwargs)
    with pytest.raises(HeadsetInputError, match=f"LiveHeadset: {named}"):
        LiveHeadset("unity", calibration=Calibration(), **kwargs)
    headset_input(log, calibration=Calibration(floor_height=-1.6))  # the floor given by the calibration
