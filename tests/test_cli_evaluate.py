"""Evaluation sets and ``hmd evaluate``: whole datasets (every window, dropped files named), the held-out
split (n of N, an empty split named), one result per source, the baseline's frame, window subsets for
sampling, baseline files. Small data: toy sequences, a fake synthetic generator, AMASS-like .npz files."""

import json
import sys
import types

import pytest
import torch

from hmdlib.cli import main
from hmdlib.data import num_windows, prepare_sequences, prepare_synthetic
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.evaluation import (
    MeanPoseBaseline,
    NearestNeighbourBaseline,
    evaluate_method,
    evaluate_poses,
    format_results_table,
    held_out_test_windows,
    import_test_windows,
    select_windows,
)
from tests.data._toy_motion import toy_dataset
from tests.data.test_amass import write_amass


@pytest.fixture
def fake_generator(monkeypatch):
    """``prepare_synthetic`` on toy sequences instead of the world (fast; the cache key is the same code)."""
    module = types.ModuleType("hmdlib.data.synthetic")

    def generate_dataset(minutes=30.0, seed=0, fps=30.0, sequence_seconds=(20, 60)):
        return toy_dataset(
            [120 + 10 * i for i in range(max(3, int(minutes * 4)))], dataset="synthetic", seed=seed
        )

    module.generate_dataset = generate_dataset
    monkeypatch.setitem(sys.modules, "hmdlib.data.synthetic", module)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Two folders of AMASS-like clips: ``a`` with 3 usable clips, a short one and a broken file; ``b`` with 2."""
    root = tmp_path_factory.mktemp("motion")
    for k, T in enumerate((400, 480, 560)):  # 120 Hz: 100, 120, 140 frames at 30 Hz
        write_amass(root / "a" / f"clip{k}.npz", T=T, fps=120.0, seed=k)
    write_amass(root / "a" / "short.npz", T=200, fps=120.0, seed=7)  # 50 frames at 30 Hz
    (root / "a" / "broken.npz").write_bytes(b"not a zip")
    for k in range(2):
        write_amass(root / "b" / f"other{k}.npz", T=360, fps=120.0, seed=10 + k)
    return root


@pytest.fixture(scope="module")
def toy_train():
    return prepare_sequences(toy_dataset([200 + 20 * i for i in range(12)], seed=3)).train


# -- evaluation sets ------------------------------------------------------------------------------------
def test_a_whole_folder_gives_every_window_and_names_every_dropped_file(folders):
    s = import_test_windows(folders / "a")
    assert s.kind == "whole" and s.windows.length == 64 and s.windows.fps == 30.0
    assert len(s) == s.total_windows == sum(num_windows(n, 64, 4) for n in (100, 120, 140))
    assert s.windows.num_sequences == 3
    reasons = {d["path"]: d["reason"] for d in s.dropped}
    assert set(reasons) == {str(folders / "a" / "short.npz"), str(folders / "a" / "broken.npz")}
    assert reasons[str(folders / "a" / "short.npz")].startswith("50 frames at 30 Hz")
    assert "not a valid .npz" in reasons[str(folders / "a" / "broken.npz")]
    assert s.describe() == f"{folders / 'a'}: every window, {len(s)} windows from 3 clips (2 files dropped)"
    headset = import_test_windows([folders / "a"], name="a", frame="headset")
    assert headset.name == "a" and headset.frame == "headset" and len(headset) == len(s)


def test_a_folder_without_a_usable_clip_is_an_error_naming_each_file(folders, tmp_path):
    write_amass(tmp_path / "short.npz", T=100, fps=120.0)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(MotionDataError) as err:
        import_test_windows(tmp_path)
    assert str(tmp_path / "short.npz") + ": 25 frames" in str(err.value)
    assert str(tmp_path / "junk.npz") in str(err.value)
    with pytest.raises(ConfigError, match="does not exist"):
        import_test_windows(tmp_path / "absent")


def test_the_held_out_split_says_how_many_of_the_windows_it_is():
    sequences = toy_dataset([150 + 10 * i for i in range(20)])
    data = prepare_sequences(sequences)
    s = held_out_test_windows(data, name="toy")
    total = sum(num_windows(q.num_frames, 64, 4) for q in sequences)
    assert s.kind == "split" and s.total_windows == total and 0 < len(s) < total
    assert s.describe() == f"toy: test split, {len(s)} of {total} windows"
    assert s.manifest_hash == data.manifest_hash


def test_the_held_out_split_of_a_folder_names_the_files_its_preparation_dropped(folders):
    from hmdlib.data import prepare_real

    s = held_out_test_windows(prepare_real(folders / "a", use_cache=False), name="a")
    assert s.total_windows == sum(num_windows(n, 64, 4) for n in (100, 120, 140)) > len(s) > 0
    assert sorted(d["path"] for d in s.dropped) == [
        str(folders / "a" / n) for n in ("broken.npz", "short.npz")
    ]
    assert s.describe().startswith(f"a: test split, {len(s)} of {s.total_windows} windows (2 files dropped)")


def test_an_empty_test_split_is_an_error_naming_the_data_and_why():
    data = prepare_sequences(toy_dataset([150, 160]))  # fewer than 3 sequences: all go to training
    with pytest.raises(
        MotionDataError,
        match=r"^two clips: the test split is empty .*toy: 2 train, 0 validation, 0 test.*--test-data",
    ):
        held_out_test_windows(data, name="two clips")


def test_select_windows():
    idx, note = select_windows(10)
    assert idx.tolist() == list(range(10)) and note is None
    idx, note = select_windows(10, 3)
    assert idx.tolist() == [0, 3, 6, 9] and note == "every 3rd window"
    idx, note = select_windows(10, max_windows=4)
    assert idx.tolist() == [0, 3, 6, 9] and note == "4 evenly spaced windows"
    idx, note = select_windows(100, 2, max_windows=3)
    assert idx.tolist() == [0, 48, 98] and note == "every 2nd window, then 3 evenly spaced windows"
    idx, note = select_windows(10, [7, 2, 2])
    assert idx.tolist() == [2, 7] and note == "2 chosen windows"
    assert select_windows(5, 1, max_windows=9)[1] is None
    assert (
        select_windows(10, 11)[1] == "every 11th window" and select_windows(30, 12)[1] == "every 12th window"
    )
    with pytest.raises(ConfigError, match="stride"):
        select_windows(10, 0)
    with pytest.raises(ConfigError, match=r"\[0, 10\)"):
        select_windows(10, [10])
    with pytest.raises(ConfigError, match="max_windows"):
        select_windows(10, max_windows=0)


# -- scoring ---------------------------------------------------------------------------------------------
def test_one_result_per_set_and_a_subset_says_so(folders, toy_train):
    base = NearestNeighbourBaseline(k=2).fit(toy_train)
    a, b = import_test_windows(folders / "a", name="a"), import_test_windows(folders / "b", name="b")
    ra, rb = evaluate_method(base, [a, b])
    assert (ra.name, rb.name) == ("a", "b")
    truth = torch.cat([x.global_poses for x in b.windows.iterate(64)])
    direct = evaluate_poses(base.predict(b.windows), truth)
    assert rb.metrics["mpjpe_cm"] == pytest.approx(direct["mpjpe_cm"], rel=1e-12)
    assert rb.metrics["num_windows"] == len(b) and len(rb.per_joint["position_cm"]) == 22
    (sub,) = evaluate_method(base, a, windows=2)
    assert (
        sub.metrics["num_windows"] == len(range(0, len(a), 2))
        and "every 2nd window" in sub.evaluation_set.describe()
    )
    table = format_results_table([ra, rb])
    assert table.splitlines()[1].split()[:2] == ["a", str(len(a))] and "MPJPE" in table
    with pytest.raises(ConfigError, match="deterministic"):
        evaluate_method(base, a, mode="sample")


def test_many_samples_per_frame_on_a_subset_of_windows(folders):
    from hmdlib.models import build_model
    from hmdlib.training import RunConfig

    model = build_model(RunConfig(setting=2, latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16))
    a = import_test_windows(folders / "a", name="a")
    (r,) = evaluate_method(
        model, a, mode="sample", num_samples=3, generator=torch.Generator().manual_seed(0), max_windows=2
    )
    assert r.metrics["num_windows"] == 2 and r.metrics["num_samples"] == 3
    assert r.metrics["sample_spread_cm"] > 0 and r.metrics["legs_sample_spread_cm"] > 0
    assert r.evaluation_set.selection == "2 evenly spaced windows" and len(r.evaluation_set) == 2
    with pytest.raises(ConfigError, match="mode='sample'"):
        evaluate_method(model, a, num_samples=2)


# -- hmd evaluate ----------------------------------------------------------------------------------------
def _run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("frame", ["pelvis", "headset"])
def test_cli_fits_and_scores_the_baseline_in_the_requested_frame(frame, tmp_path, fake_generator, capsys):
    """Regression: --frame pelvis used to fit and score the baseline in the headset frame."""
    cache, out = tmp_path / "cache", tmp_path / "knn.json"
    argv = ["evaluate", "--baseline", "knn", "--k", "2", "--minutes", "3", "--frame", frame]
    code, printed, _ = _run([*argv, "--cache-dir", str(cache), "--output", str(out)], capsys)
    assert code == 0
    payload = json.loads(out.read_text())
    data = prepare_synthetic(3, 0, frame, cache)
    truth = torch.cat([b.global_poses for b in data.test.iterate(64)])
    expected = {
        f: evaluate_poses(
            NearestNeighbourBaseline(k=2, frame=f).fit(data.train, data.validation).predict(data.test), truth
        )
        for f in ("pelvis", "headset")
    }
    other = "headset" if frame == "pelvis" else "pelvis"
    assert payload["metrics"]["mpjpe_cm"] == pytest.approx(expected[frame]["mpjpe_cm"], rel=1e-9)
    assert payload["metrics"]["mpjpe_cm"] != pytest.approx(expected[other]["mpjpe_cm"], rel=1e-3)
    assert f"frame='{frame}'" in payload["method"]["baseline"]
    total = held_out_test_windows(data).total_windows
    assert f"synthetic: test split, {len(data.test)} of {total} windows ({frame} frame)" in printed


def test_cli_scores_whole_datasets_one_row_each_and_saves_and_loads_the_baseline(
    folders, tmp_path, fake_generator, capsys
):
    cache, saved = tmp_path / "cache", tmp_path / "mean.pt"
    argv = ["evaluate", "--baseline", "mean", "--minutes", "3", "--cache-dir", str(cache)]
    sources = [str(folders / "a"), str(folders / "b")]
    code, printed, _ = _run(
        [*argv, "--test-data", *sources, "--save-baseline", str(saved), "--output", str(tmp_path / "m.json")],
        capsys,
    )
    assert code == 0 and saved.is_file()
    payload = json.loads((tmp_path / "m.json").read_text())
    assert [r["set"]["name"] for r in payload["results"]] == sources
    assert [r["set"]["kind"] for r in payload["results"]] == ["whole", "whole"]
    assert payload["results"][0]["set"]["windows"] == len(import_test_windows(folders / "a"))
    assert f"dropped {folders / 'a' / 'short.npz'}: 50 frames at 30 Hz" in printed
    assert "one row per set" in printed and f"{folders / 'a'}: every window" in printed
    assert "metrics" not in payload  # several sets: only the per-set results

    code, printed, _ = _run(
        [
            "evaluate",
            "--baseline-file",
            str(saved),
            "--test-data",
            sources[1],
            "--output",
            str(tmp_path / "f.json"),
        ],
        capsys,
    )
    assert code == 0
    loaded = json.loads((tmp_path / "f.json").read_text())
    assert loaded["metrics"] == payload["results"][1]["metrics"]
    assert loaded["method"]["kind"] == "baseline_file" and loaded["frame"] == "pelvis"

    code, _, err = _run(
        ["evaluate", "--baseline-file", str(saved), "--frame", "headset", "--test-data", sources[1]], capsys
    )
    assert code == 2 and "fitted in the pelvis frame" in err
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    code, _, err = _run(
        ["evaluate", "--baseline-file", str(tmp_path / "bad.pt"), "--test-data", sources[1]], capsys
    )
    assert code == 2 and "bad.pt cannot be read" in err


def test_cli_an_empty_split_is_a_clear_error_not_a_traceback(folders, tmp_path, capsys):
    argv = ["evaluate", "--baseline", "mean", "--data", str(folders / "b"), "--cache-dir", str(tmp_path)]
    code, _, err = _run(argv, capsys)
    assert code == 2
    assert f"hmd evaluate: error: {folders / 'b'}: the test split is empty" in err and "--test-data" in err


def test_cli_a_window_subset_is_stated(folders, tmp_path, fake_generator, capsys):
    argv = ["evaluate", "--baseline", "mean", "--minutes", "3", "--cache-dir", str(tmp_path), "--every", "2"]
    code, printed, _ = _run(
        [*argv, "--test-data", str(folders / "a"), "--output", str(tmp_path / "e.json")], capsys
    )
    n = len(import_test_windows(folders / "a"))
    assert code == 0 and f"scored on {len(range(0, n, 2))} of them (every 2nd window)" in printed
    assert json.loads((tmp_path / "e.json").read_text())["metrics"]["num_windows"] == len(range(0, n, 2))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--save-baseline", "x.pt", "--baseline-file", "y.pt"], "only with --baseline"),
        (["--test-data", "synthetic"], "no whole-dataset form"),
        (["--samples", "3"], "needs --checkpoint or --course-model, and --mode sample"),
        (["--every", "0"], "--every: must be a positive integer"),
        (["--interval-level", "90"], "--interval-level: must be strictly between 0 and 1"),
    ],
)
def test_cli_bad_combinations_are_named(extra, message, capsys):
    argv = ["evaluate"] + ([] if "--baseline-file" in extra else ["--baseline", "mean"]) + extra
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors (mutually exclusive options)
        code = exc.code
    assert code == 2 and message in capsys.readouterr().err


def test_cli_scores_a_shipped_course_model_as_its_manifest_does(tmp_path, capsys):
    from hmdlib.course import course_metrics, course_world, load_course_model

    out = tmp_path / "model2.json"
    code, text, _ = _run(
        ["evaluate", "--course-model", "model2", "--every", "256", "--output", str(out)], capsys
    )
    assert code == 0 and "model2-mean on course world 'course'" in text
    payload = json.loads(out.read_text())
    assert (
        payload["method"]["kind"] == "course_model" and payload["start_frame"] == 15
    )  # the manifest's frames
    data = course_world("course")
    expected = course_metrics(load_course_model("model2", data), data, stride=256)
    got = payload["results"][0]["metrics"]
    for key in ("position_error_cm", "legs_position_error_cm", "velocity_error_cm_s"):
        assert got[key] == pytest.approx(expected[key], rel=1e-5), key


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--course-model", "model9"], "course model 'model9' is not shipped"),
        (["--course-model", "mlp16", "--mode", "sample"], "'mlp16' is a baseline, not a VAE"),
        (["--course-model", "model2", "--frame", "headset"], "was trained in the pelvis frame"),
        (["--course-model", "model2", "--data", "synthetic"], "--course-model and --data"),
    ],
)
def test_cli_course_model_errors_are_named(argv, message, capsys):
    code, _, err = _run(["evaluate", *argv], capsys)
    assert code == 2 and message in err


@pytest.mark.real_data
def test_a_whole_real_folder_scores_more_windows_than_its_split(shared_data, tmp_path):
    from hmdlib.data import prepare_real

    whole = import_test_windows(shared_data / "cmu", name="cmu")
    split = held_out_test_windows(prepare_real(shared_data / "cmu", cache_dir=tmp_path), name="cmu")
    assert split.total_windows == len(whole) > len(split) > 0
    (r,) = evaluate_method(
        MeanPoseBaseline().fit(prepare_real(shared_data / "cmu", cache_dir=tmp_path).train), whole
    )
    assert r.metrics["num_windows"] == len(whole)


def test_cli_a_checkpoint_draws_samples_on_a_subset_of_whole_datasets(folders, tmp_path, capsys):
    from hmdlib.training import RunConfig, train
    from tests.models._data import tiny_training_data

    config = RunConfig(
        setting=2, latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16, max_epochs=1, device="cpu"
    )
    checkpoint = train(config, tiny_training_data(), tmp_path / "run").checkpoint_path
    argv = ["evaluate", "--checkpoint", str(checkpoint), "--mode", "sample", "--samples", "3"]
    argv += ["--sample-windows", "2", "--test-data", str(folders / "a"), str(folders / "b")]
    code, printed, _ = _run([*argv, "--output", str(tmp_path / "s.json")], capsys)
    assert code == 0
    results = json.loads((tmp_path / "s.json").read_text())["results"]
    assert [r["metrics"]["num_windows"] for r in results] == [2, 2]
    assert all(
        r["metrics"]["num_samples"] == 3 and r["metrics"]["legs_sample_spread_cm"] > 0 for r in results
    )
    assert (
        "(2 windows x 64 frames x 3 samples)" in printed
        and "scored on 2 of them (2 evenly spaced windows)" in printed
    )
    # beside each accuracy table: smoothness per body part, and the samples' interval coverage
    assert printed.count("smoothness: pred vs true") == 2 and printed.count("interval coverage") == 2
    assert "central 90 % intervals of 3 samples" in printed and "holds 50.0 %" in printed  # (3 + 1 - 2) / 4
    for r in results:
        m = r["metrics"]
        assert 0 <= m["legs_interval_coverage_pct"] <= 100 and m["interval_expected_coverage_pct"] == 50.0
        assert m["legs_acceleration_ratio"] > 0 and m["head_and_hands_gt_jitter_km_s3"] > 0
    code, _, err = _run(
        ["evaluate", "--checkpoint", str(checkpoint), "--data", "x", "--test-data", "y"], capsys
    )
    assert code == 2 and "--data would be unused" in err
    assert "unfinished run" not in printed
    # a run still training is scored, and the output says so
    from hmdlib.checkpoint_io import read_checkpoint, save_checkpoint

    payload = read_checkpoint(checkpoint)
    payload["finished"] = False
    save_checkpoint(tmp_path / "unfinished.pt", payload)
    argv = ["evaluate", "--checkpoint", str(tmp_path / "unfinished.pt"), "--sample-windows", "1"]
    code, printed, _ = _run(
        [*argv, "--test-data", str(folders / "a"), "--output", str(tmp_path / "u.json")], capsys
    )
    assert code == 0 and "unfinished.pt is an unfinished run: 1 of 1 epochs trained" in printed
    assert json.loads((tmp_path / "u.json").read_text())["method"]["finished"] is False
