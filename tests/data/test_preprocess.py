"""The paper's preprocessing (Sec. 5.1): resampling, counting rule, split, canonical frames, bad input."""

import math

import numpy as np
import pytest
import torch

from hmdlib.data.datasets import SOURCE_FPS_RANGE, check_source_fps, prepare_sequences, resample
from hmdlib.data.preprocess import (
    canonical_transforms,
    downsample,
    downsample_factor,
    heading_angle,
    num_windows,
    split_counts,
    split_sequences,
    window_starts,
    yaw_rotation,
)
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import HEAD, PELVIS
from tests.data._toy_motion import toy_dataset, toy_sequence


# -- resampling -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fps,k", [(120, 4), (60, 2), (30, 1), (100, 3), (50, 2), (24, 1), (240, 8), (25, 1)])
def test_downsample_factor_table(fps, k):
    assert downsample_factor(fps) == k


def test_downsample_factor_matches_brute_force():
    rng = np.random.default_rng(0)
    for fps in rng.uniform(1, 500, 200):
        best = min(range(1, 1000), key=lambda k: (abs(fps / k - 30.0), k))
        assert downsample_factor(float(fps)) == best


@pytest.mark.parametrize("fps", [0, -30, float("nan"), float("inf"), "fast"])
def test_downsample_factor_rejects_bad_rates(fps):
    with pytest.raises(MotionDataError, match="fps"):
        downsample_factor(fps)


def test_non_positive_fps_sequence_is_rejected():
    with pytest.raises(MotionDataError, match="frame rate"):
        toy_sequence(100, fps=0.0)
    s = toy_sequence(100)
    s.fps = -1.0  # mutated after construction: preprocessing still refuses it
    with pytest.raises(MotionDataError, match="fps"):
        prepare_sequences([s])


def test_downsample_keeps_every_kth_frame_and_factors():
    s = toy_sequence(401, fps=120.0)
    r = downsample(s)
    assert r.fps == pytest.approx(30.0) and r.num_frames == math.ceil(401 / 4)
    torch.testing.assert_close(r.local_rotations, s.local_rotations[::4])
    np.testing.assert_array_equal(r.factors["frame_index"], np.arange(0, 401, 4))
    assert downsample(toy_sequence(50, fps=30.0)).num_frames == 50


# -- the counting rule ------------------------------------------------------------------------------------
@pytest.mark.parametrize("length,stride", [(16, 4), (64, 4), (1, 1), (5, 3)])
def test_num_windows_formula(length, stride):
    for T in range(0, 300):
        brute = len(range(0, T - length + 1, stride)) if T >= length else 0
        assert num_windows(T, length, stride) == brute
        expected = (T - length) // stride + 1 if T >= length else 0
        assert num_windows(T, length, stride) == expected
        starts = window_starts(T, length, stride)
        assert len(starts) == brute and (len(starts) == 0 or starts[-1] + length <= T)


def test_worked_example_window_counts():
    lengths = [64, 65, 67, 68, 1000]
    # floor((T - 16) / 4) + 1 and floor((T - 64) / 4) + 1, worked by hand
    assert [num_windows(T, 16) for T in lengths] == [13, 13, 13, 14, 247]
    assert [num_windows(T, 64) for T in lengths] == [1, 1, 1, 2, 235]
    data = prepare_sequences(toy_dataset(lengths + [63, 10]))
    manifest = data.manifest
    by_name = {r["name"]: r for r in manifest["sequences"]}
    assert len(by_name) == 5 and manifest["counts"]["total"]["dropped_short"] == 2
    assert sorted(d["frames"] for d in manifest["dropped"]) == [10, 63]
    for split, windows, L in [
        ("train", data.train, 16),
        ("validation", data.validation, 16),
        ("test", data.test, 64),
    ]:
        frames = [by_name[n]["frames"] for n in windows.sequence_names]
        assert all(by_name[n]["split"] == split for n in windows.sequence_names)
        assert len(windows) == sum(num_windows(T, L) for T in frames)
        assert manifest["counts"]["total"]["windows"][split] == len(windows)
    assert [
        len(data.train.sequence_names),
        len(data.validation.sequence_names),
        len(data.test.sequence_names),
    ] == [3, 1, 1]


# -- the split --------------------------------------------------------------------------------------------
def test_split_counts():
    assert split_counts(1) == (1, 0, 0) and split_counts(2) == (2, 0, 0)
    assert split_counts(3) == (1, 1, 1)
    for n in (3, 10, 40, 100, 524, 5000):
        n_train, n_val, n_test = split_counts(n)
        assert n_train + n_val + n_test == n and n_val >= 1 and n_test >= 1
        assert abs(n_test - 0.05 * n) <= max(1, 0.5) and abs(n_val - 0.05 * (n - n_test)) <= 1
    with pytest.raises(ConfigError, match="test_fraction"):
        split_counts(10, test_fraction=1.5)


def test_split_is_seeded_per_dataset_and_order_independent():
    keys = [("a", f"a{i:03d}") for i in range(100)] + [("b", f"b{i}") for i in range(3)] + [("c", "c0")]
    splits = split_sequences(keys, seed=7)
    assert splits == split_sequences(keys, seed=7)
    order = np.random.default_rng(1).permutation(len(keys))
    shuffled = split_sequences([keys[i] for i in order], seed=7)
    assert [shuffled[list(order).index(i)] for i in range(len(keys))] == splits
    assert split_sequences(keys, seed=8) != splits
    for dataset, n in (("a", 100), ("b", 3), ("c", 1)):
        got = [s for (d, _), s in zip(keys, splits, strict=True) if d == dataset]
        assert (got.count("train"), got.count("validation"), got.count("test")) == split_counts(n)
    with pytest.raises(MotionDataError, match="duplicate"):
        split_sequences([("a", "x"), ("a", "x")])


def test_splits_are_by_sequence_never_by_window():
    data = prepare_sequences(toy_dataset([100 + 7 * i for i in range(60)]), split_seed=3)
    names = [set(w.sequence_names) for w in (data.train, data.validation, data.test)]
    assert not (names[0] & names[1] or names[0] & names[2] or names[1] & names[2])
    assert sum(len(n) for n in names) == 60 and len(names[2]) == 3 and len(names[1]) == 3


# -- canonical frames -------------------------------------------------------------------------------------
def _random_world_motion(generator):
    """Yaw about Y and a horizontal translation: the motions the canonical frame must remove."""
    yaw = torch.rand((), generator=generator) * 2 * math.pi
    shift = torch.randn(3, generator=generator)
    shift[1] = 0.0
    return se3.from_rotation_translation(yaw_rotation(yaw), shift)


@pytest.mark.parametrize("frame,joint", [("pelvis", PELVIS), ("headset", HEAD)])
def test_canonical_frame_faces_plus_z_at_the_origin(frame, joint):
    s = toy_sequence(200, seed=4)
    poses = s.global_poses()[::10]  # 20 "final frames"
    C = canonical_transforms(poses, frame)
    ref = (C[:, None] @ poses)[:, joint]
    torch.testing.assert_close(ref[:, [0, 2], 3], torch.zeros(len(poses), 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(ref[:, 1, 3], poses[:, joint, 1, 3])  # height above the floor is kept
    forward = ref[:, :3, 2]
    assert torch.all(forward[:, 0].abs() < 1e-5) and torch.all(forward[:, 2] > 0)
    # C is a rotation about Y plus a translation: vertical axis untouched
    torch.testing.assert_close(C[:, :3, 1], torch.tensor([0.0, 1.0, 0.0]).expand(len(poses), 3))
    ref0 = (canonical_transforms(poses, frame, keep_height=False)[:, None] @ poses)[:, joint, :3, 3]
    torch.testing.assert_close(ref0, torch.zeros_like(ref0), atol=1e-5, rtol=0)


@pytest.mark.parametrize("frame", ["pelvis", "headset"])
def test_canonical_frame_is_invariant_to_world_yaw_and_translation(frame):
    g = torch.Generator().manual_seed(0)
    poses = toy_sequence(64, seed=5).global_poses()
    for _ in range(5):
        M = _random_world_motion(g)
        moved = M @ poses
        a = canonical_transforms(poses[-1], frame) @ poses
        b = canonical_transforms(moved[-1], frame) @ moved
        torch.testing.assert_close(a, b, atol=2e-5, rtol=0)


def test_headset_frame_uses_no_pelvis_information():
    poses = toy_sequence(64, seed=6).global_poses()
    perturbed = poses.clone()
    perturbed[..., PELVIS, :, :] = se3.exp(torch.randn(64, 6))  # pelvis moved arbitrarily
    torch.testing.assert_close(
        canonical_transforms(poses[-1], "headset"), canonical_transforms(perturbed[-1], "headset")
    )
    assert not torch.allclose(
        canonical_transforms(poses[-1], "pelvis"), canonical_transforms(perturbed[-1], "pelvis")
    )


def test_heading_falls_back_when_forward_axis_is_vertical():
    # pitched forward by 90 degrees: +Z points down, +Y (up) points along the old forward direction
    yaw = torch.tensor(0.7)
    R = yaw_rotation(yaw) @ so3.exp(torch.tensor([math.pi / 2, 0.0, 0.0]))
    assert R[1, 2].abs() > 0.999
    torch.testing.assert_close(heading_angle(R), yaw)
    torch.testing.assert_close(heading_angle(yaw_rotation(yaw)), yaw)


def test_unknown_frame_and_empty_or_short_input():
    with pytest.raises(ConfigError, match="frame"):
        canonical_transforms(toy_sequence(10).global_poses(), "camera")
    with pytest.raises(ConfigError, match="frame"):
        prepare_sequences(toy_dataset([100]), frame="camera")
    with pytest.raises(MotionDataError, match="no sequences"):
        prepare_sequences([])
    with pytest.raises(MotionDataError, match="shorter than L_test = 64"):
        prepare_sequences(toy_dataset([10, 63, 200], fps=120.0))  # 200 frames at 120 Hz -> 50 at 30 Hz


def test_mixed_rates_are_resampled_and_recorded():
    seqs = (
        toy_dataset([400], fps=120.0)
        + toy_dataset([200], fps=60.0, dataset="b")
        + toy_dataset([100], dataset="c")
    )
    data = prepare_sequences(seqs)
    recs = {r["dataset"]: r for r in data.manifest["sequences"]}
    assert {d: (r["source_fps"], r["downsample"], r["frames"]) for d, r in recs.items()} == {
        "toy": (120.0, 4, 100),
        "b": (60.0, 2, 100),
        "c": (30.0, 1, 100),
    }
    assert data.train.fps == 30.0 and data.manifest["log"] == []


def test_rates_that_decimation_cannot_reach_are_interpolated_to_exactly_30_hz():
    """Issue 11: a 100 Hz clip was decimated to 33.3 Hz and, beside 30 Hz clips, windowed as 30 Hz, so
    velocities and jitter were 11 % off. Now it is interpolated to 30 Hz and every window's rate is true."""
    seqs = toy_dataset([400], fps=100.0) + toy_dataset([100], dataset="b")  # 100 Hz beside 30 Hz
    data = prepare_sequences(seqs)
    assert data.train.fps == 30.0 and data.manifest["log"] == []
    rec = {r["dataset"]: r for r in data.manifest["sequences"]}["toy"]
    assert rec["fps"] == 30.0 and rec["downsample"] is None and rec["frames"] == 120  # floor(399 * 0.3) + 1
    assert rec["resampled"] == "interpolated 100 -> 30 Hz (slerp, linear root)"
    # the toy root walks +Z at exactly 0.8 m/s: the windows' velocity must be 0.8 m/s at their label
    i = data.train.sequence_names.index("toy_000")
    root = data.train.sequence_poses(i)[:, PELVIS, :3, 3].double()
    speed = (root[1:, 2] - root[:-1, 2]) * data.train.fps
    torch.testing.assert_close(speed, torch.full_like(speed, 0.8), atol=1e-4, rtol=0)


@pytest.mark.parametrize("fps", [100.0, 50.0, 24.0, 250.0, 59.94 * 2 + 3])
def test_resample_interpolates_the_motion_at_the_target_times(fps):
    """Against the analytic motion: the toy sequence's axis-angle sinusoids evaluated at t = n / 30."""
    s = toy_sequence(int(3 * fps), fps=fps, seed=2)
    r = resample(s)
    assert r.fps == 30.0 and r.num_frames == int(np.floor((s.num_frames - 1) * 30.0 / fps + 1e-9)) + 1
    truth = toy_sequence(r.num_frames, fps=30.0, seed=2)  # the same functions of time, sampled at 30 Hz
    angle = so3.geodesic_angle(r.local_rotations.double(), truth.local_rotations.double())
    assert angle.max() < 2e-3  # radians: slerp between frames <= 1/24 s apart on slow sinusoids
    torch.testing.assert_close(r.root_position, truth.root_position, atol=2e-3, rtol=0)
    nearest = np.minimum(np.rint(np.arange(r.num_frames) * fps / 30.0).astype(int), s.num_frames - 1)
    np.testing.assert_array_equal(r.factors["frame_index"], nearest)


@pytest.mark.parametrize("fps", [30.0, 60.0, 120.0, 240.0, 30.00003, 120.0048])
def test_resample_decimates_where_an_integer_factor_reaches_30_hz(fps):
    """Exactly the paper's decimation (bit-identical: 30 Hz data, the synthetic world, is returned as is)."""
    s = toy_sequence(500, fps=fps)
    r = resample(s)
    d = downsample(s)
    assert r.fps == d.fps and torch.equal(r.local_rotations, d.local_rotations)
    assert torch.equal(r.root_position, d.root_position)
    if downsample_factor(fps) == 1:
        assert r is s


@pytest.mark.parametrize("fps", [10.0, 19.9, 2001.0, 1e9])
def test_frame_rates_outside_the_accepted_range_are_refused(fps):
    lo, hi = SOURCE_FPS_RANGE
    assert (lo, hi) == (20.0, 2000.0)
    with pytest.raises(
        MotionDataError, match=r"memory/toy \(toy\): frame rate \(fps\) must be a number of Hz"
    ):
        prepare_sequences([toy_sequence(400, fps=fps)])
    with pytest.raises(MotionDataError, match="clip.bvh: frame rate"):
        check_source_fps(fps, "clip.bvh")


def test_mixed_rates_after_resampling_are_refused_not_mislabelled(monkeypatch):
    """resample() makes it impossible; should it ever happen, the windows are not labelled with a wrong rate."""
    import hmdlib.data.datasets as datasets

    monkeypatch.setattr(datasets, "resample", lambda s, target_fps: s)  # as before: 100 Hz stays 100 Hz
    seqs = toy_dataset([400], fps=100.0) + toy_dataset([100], dataset="b")
    with pytest.raises(MotionDataError, match=r"refusing to mix: memory/toy_000 \(toy_000\): 100 Hz"):
        prepare_sequences(seqs)


def test_every_dropped_clip_is_named_with_its_length():
    seqs = toy_dataset([100, 40], fps=30.0) + toy_dataset([200], fps=120.0, dataset="b")
    data = prepare_sequences(seqs)
    assert [d["name"] for d in data.manifest["dropped"]] == ["toy_001", "b_000"]
    assert data.manifest["log"] == [
        "dropped memory/toy_001 (toy_001): 40 frames at 30 Hz, shorter than L_test = 64 frames (the shortest "
        "clip the preprocessing keeps)",
        "dropped memory/b_000 (b_000): 50 frames at 30 Hz (~200 at 120 Hz in the source), shorter than L_test "
        "= 64 frames (the shortest clip the preprocessing keeps)",
    ]
    with pytest.raises(MotionDataError) as err:  # none long enough: every clip named, not just a count
        prepare_sequences(seqs[1:])
    assert "memory/toy_001 (toy_001): 40 frames at 30 Hz" in str(err.value)
    assert "memory/b_000 (b_000): 50 frames at 30 Hz (~200 at 120 Hz in the source)" in str(err.value)
