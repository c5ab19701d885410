"""The error budget's pieces (hmdlib.experiments.error_budget): clip names, the two splits, the canonical
samples' invariance to a rigid motion of the whole clip, the scoring, and a tiny budget step on a few real
Bandai clips (skipped without ../shared/data)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from hmdlib.data.preprocess import canonical_transform_from_reference, split_sequences, yaw_rotation
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.evaluation.baselines import history_indices
from hmdlib.experiments import error_budget as eb
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import LEGS


def _clip(name: str, frames: int = 4, joints: int = 21, generator: torch.Generator | None = None):
    """A BudgetClip of random poses (native skeleton), named like a Bandai file."""
    g = generator or torch.Generator().manual_seed(0)
    dataset, content, style, trial = eb.parse_clip_name(name)

    def poses(*shape):
        R = so3.exp(torch.randn(*shape, 3, generator=g))
        return se3.from_rotation_translation(R, torch.randn(*shape, 3, generator=g))

    return eb.BudgetClip(
        name, dataset, content, style, trial, "native",
        observed=poses(frames, 3), head=poses(frames), pelvis=poses(frames),
        joints=torch.randn(frames, joints, 3, generator=g),
    )  # fmt: skip


# ---- names and splits -----------------------------------------------------------------------------------
def test_clip_names_parse_into_dataset_content_style_trial():
    assert eb.parse_clip_name("dataset-2_walk-turn-left_normal_003") == (
        "dataset-2",
        "walk-turn-left",
        "normal",
        3,
    )
    assert eb.parse_clip_name("dataset-1_bow_not-confident_001") == ("dataset-1", "bow", "not-confident", 1)


@pytest.mark.parametrize("bad", ["walk_normal_003", "dataset-2_walk_normal", "dataset-2_walk_normal_x1"])
def test_a_clip_name_that_is_not_bandais_is_refused_by_name(bad):
    with pytest.raises(MotionDataError, match=bad):
        eb.parse_clip_name(bad)


def _library():
    names = [f"dataset-1_bow_{s}_001" for s in ("happy", "sad", "old")]
    names += [
        f"dataset-2_{c}_{s}_{t:03d}"
        for c in ("walk", "run")
        for s in ("normal", "active")
        for t in range(1, 6)
    ]
    return [_clip(n) for n in names]


def test_the_prototype_split_holds_out_one_dataset2_trial_and_trains_on_the_rest():
    clips = _library()
    train, validation, test = eb.split_clips(clips, "prototype")
    assert validation == []
    assert {c.name for c in test} == {
        f"dataset-2_{c}_{s}_005" for c in ("walk", "run") for s in ("normal", "active")
    }
    assert {c.name for c in train} == {c.name for c in clips} - {c.name for c in test}
    assert all(eb.familiar(c, train) for c in test)  # every test motion has other takes in training

    train, _, test = eb.split_clips(clips, "prototype", test_trial=4, train_trials=(1, 2))
    assert {c.trial for c in test} == {4} and {c.dataset for c in test} == {"dataset-2"}
    assert {(c.dataset, c.trial) for c in train} == {("dataset-1", 1), ("dataset-2", 1), ("dataset-2", 2)}
    with pytest.raises(MotionDataError, match="test_trial"):
        eb.split_clips(clips, "prototype", test_trial=9)
    with pytest.raises(ConfigError, match="split"):
        eb.split_clips(clips, "random")


def test_the_project_split_is_the_studys_split_of_the_same_clip_names():
    clips = _library()
    train, validation, test = eb.split_clips(clips, "project")
    expected = split_sequences([("bandai", c.name) for c in clips], 0)
    for part, clips_of in (("train", train), ("validation", validation), ("test", test)):
        assert [c.name for c in clips_of] == [
            c.name for c, s in zip(clips, expected, strict=True) if s == part
        ]
    assert len(train) + len(validation) + len(test) == len(clips) and len(test) >= 1 and len(validation) >= 1


# ---- samples ------------------------------------------------------------------------------------------------
def test_sample_indices_give_full_histories_and_the_projects_padded_windows():
    t, hist = eb.sample_indices(40, "full")
    assert t.tolist() == list(range(15, 40))
    assert torch.equal(hist, t[:, None] - 15 + torch.arange(16))
    t, hist = eb.sample_indices(40, "train", stride=4)
    assert t.tolist() == [15, 19, 23, 27, 31, 35, 39]
    t, hist = eb.sample_indices(72, "windows")  # 64-frame windows at stride 4: starts 0, 4, 8
    assert hist.shape == (3 * 64, 16)
    assert torch.equal(hist[64:128], 4 + history_indices(64, 16))  # the window's first frame repeated
    assert torch.equal(t, hist[:, -1])


@pytest.mark.parametrize("frame", ["headset", "pelvis"])
def test_canonical_samples_do_not_change_under_a_rigid_yaw_and_translation_of_the_clip(frame):
    clip = _clip("dataset-2_walk_normal_001", frames=20)
    G = se3.from_rotation_translation(yaw_rotation(torch.tensor(2.1)), torch.tensor([3.0, 0.0, -7.0]))
    moved = eb.BudgetClip(
        clip.name, clip.dataset, clip.content, clip.style, clip.trial, clip.skeleton,
        observed=G @ clip.observed, head=G @ clip.head, pelvis=G @ clip.pelvis,
        joints=clip.joints @ G[:3, :3].T + G[:3, 3],
    )  # fmt: skip
    t, hist = eb.sample_indices(clip.num_frames, "full")
    x, y = eb.canonical_samples(clip, t, hist, frame)
    x2, y2 = eb.canonical_samples(moved, t, hist, frame)
    assert x.shape == (5, 16 * 36) and y.shape == (5, 21, 3)
    torch.testing.assert_close(x2, x, atol=1e-4, rtol=0)
    torch.testing.assert_close(y2, y, atol=1e-4, rtol=0)
    # the reference sits above the origin, facing +Z; heights are kept
    ref = (clip.head if frame == "headset" else clip.pelvis)[t]
    C = canonical_transform_from_reference(ref)
    local = C @ ref
    torch.testing.assert_close(local[:, [0, 2], 3], torch.zeros(5, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(local[:, 1, 3], ref[:, 1, 3], atol=1e-5, rtol=0)


# ---- scoring --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("skeleton, joints", [("native", 21), ("smpl", 22)])
def test_a_known_offset_scores_exactly_that_error(skeleton, joints):
    truth = torch.randn(7, joints, 3)
    out = eb.score_positions(truth + torch.tensor([0.03, 0.0, -0.04]), truth, skeleton)
    for key in ("mpjpe_cm", "legs_cm", "mpjpe21_cm"):
        assert out[key] == pytest.approx(5.0, abs=1e-5)
    assert out["samples"] == 7
    legs = eb.NATIVE_LEGS if skeleton == "native" else LEGS
    shifted = truth.clone()
    shifted[:, list(legs), 1] += 0.02  # 2 cm on the 8 leg joints only
    out = eb.score_positions(shifted, truth, skeleton)
    assert out["legs_cm"] == pytest.approx(2.0, abs=1e-5)
    assert out["mpjpe_cm"] == pytest.approx(2.0 * 8 / joints, abs=1e-5)


def test_the_native_legs_are_the_smpl_legs_under_the_joint_map():
    assert sorted(eb.SMPL_OF_NATIVE[j] for j in eb.NATIVE_LEGS) == sorted(LEGS)
    assert len(set(eb.SMPL_OF_NATIVE)) == 21 and 6 not in eb.SMPL_OF_NATIVE  # spine2 has no counterpart


def test_budget_steps_refuse_impossible_settings_by_name():
    with pytest.raises(ConfigError, match="model"):
        eb.BudgetStep("x", skeleton="native", model="project")
    with pytest.raises(ConfigError, match="early_stopping"):
        eb.BudgetStep("x", early_stopping=True)
    with pytest.raises(ConfigError, match="epochs"):
        eb.BudgetStep("x", epochs=0)
    with pytest.raises(ConfigError, match="torso"):
        eb.BudgetStep("x", skeleton="smpl", torso="bent")


def test_the_position_mlp_fits_a_linear_map_it_can_represent():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(512, 6, generator=g)
    y = (x @ torch.randn(6, 63, generator=g) * 0.1).reshape(512, 21, 3)
    model = eb.fit_position_mlp(x, y, width=64, depth=1, epochs=100, seed=0)
    before = eb.score_positions(y.mean(0).expand_as(y), y, "native")["mpjpe_cm"]
    assert eb.score_positions(model(x), y, "native")["mpjpe_cm"] < 0.1 * before
    with pytest.raises(ConfigError, match="width"):
        eb.fit_position_mlp(x, y, width=0)


# ---- real clips --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walk_files(shared_data):
    files = sorted((shared_data / "bandai" / "dataset-2").glob("dataset-2_walk_normal_00[1-5].bvh"))
    if len(files) != 5:
        pytest.skip(f"the five dataset-2 walk_normal takes are not in {shared_data / 'bandai'}")
    return files


def test_a_tiny_budget_step_on_real_clips_scores_every_frame_both_ways(walk_files):
    for skeleton, model in (("native", "positions"), ("smpl", "project")):
        clips = eb.load_budget_clips(walk_files, skeleton)
        assert [c.trial for c in clips] == [1, 2, 3, 4, 5] and clips[0].joints.shape[1:] == (
            21 if skeleton == "native" else 22,
            3,
        )
        train, _, test = eb.split_clips(clips, "prototype")
        step = eb.BudgetStep(
            "tiny", skeleton=skeleton, model=model, width=32, depth=1, epochs=1, train_stride=8
        )
        result = eb.run_budget_step(step, train, test)
        (clip,) = test
        assert result["full"]["samples"] == clip.num_frames - 15
        assert result["windows"]["samples"] == 64 * ((clip.num_frames - 64) // 4 + 1)
        assert result["groups"]["familiar"]["clips"] == 1 and "new motion" not in result["groups"]
        for mode in ("full", "windows"):
            assert all(
                math.isfinite(result[mode][k]) and result[mode][k] > 0 for k in ("mpjpe_cm", "legs_cm")
            )
        if model == "project":  # the module's window protocol is the project's evaluate_method
            assert result["evaluate_method"]["mpjpe_cm"] == pytest.approx(
                result["windows"]["mpjpe_cm"], rel=1e-5
            )
            assert result["evaluate_method"]["legs_cm"] == pytest.approx(
                result["windows"]["legs_cm"], rel=1e-5
            )
        with pytest.raises(ConfigError, match="skeleton"):
            eb.run_budget_step(
                eb.BudgetStep("other", skeleton="smpl" if skeleton == "native" else "native"), train, test
            )


def test_the_driver_writes_its_json_and_table(walk_files, tmp_path, capsys):
    data = tmp_path / "bandai"
    data.mkdir()
    for f in walk_files:
        (data / f.name).symlink_to(f)
    assert (
        eb.main(
            ["--data", str(data), "--out", str(tmp_path / "out"), "--epochs", "1", "--steps", "proto-stride4"]
        )
        == 0
    )
    report = json.loads((tmp_path / "out" / "budget.json").read_text())
    (step,) = report["steps"]
    assert (
        step["step"]["name"] == "proto-stride4"
        and step["step"]["train_stride"] == 4
        and step["test_clips"] == 1
    )
    assert "| proto-stride4 |" in capsys.readouterr().out


def test_the_driver_names_a_bad_argument(tmp_path):
    with pytest.raises(MotionDataError, match="--data"):
        eb.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    with pytest.raises(ConfigError, match="--steps"):
        eb.main(["--data", str(tmp_path), "--out", str(tmp_path / "out"), "--steps", "prototype", "warp"])
    with pytest.raises(ConfigError, match="--epochs"):
        eb.main(["--data", str(tmp_path), "--out", str(tmp_path / "out"), "--epochs", "0"])
