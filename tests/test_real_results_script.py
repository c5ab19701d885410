"""scripts/real_results.py: argument handling, a tiny run on synthetic data, the report; real data when present."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rr():
    spec = importlib.util.spec_from_file_location("real_results", ROOT / "scripts" / "real_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TINY = ["--set", "latent_dim=4", "num_blocks=1", "hidden_dim=16", "sequence_channels=8", "batch_size=64"]


def test_arguments(rr, tmp_path, capsys):
    parser = rr.build_parser()
    args = parser.parse_args(["run", "--frame", "headset", "--models", "2", "4", "--baselines", "knn16"])
    assert (args.frame, args.models, args.baselines) == ("headset", [2, 4], ["knn16"])
    assert args.max_epochs >= 1 and args.out == rr.DEFAULT_OUT
    for bad in (["run", "--frame", "hips"], ["run", "--models", "7"], ["run", "--baselines", "svm"], []):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)
    # a missing data folder is an error naming the argument, exit status 2
    assert rr.main(["run", "--data-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "--data-dir" in capsys.readouterr().err
    assert rr.main(["report", "--out", str(tmp_path / "empty")]) == 2


def test_single_frame_windows_are_canonical_at_themselves(rr):
    from tests.models._data import tiny_training_data

    data = tiny_training_data()
    single = rr.single_frame_windows(data.train, stride=3)
    assert single.length == 1 and len(single) == sum(
        -(-int(n) // 3) for n in data.train.sequence_offsets.diff()
    )
    pelvis = single.batch(torch.arange(len(single))).global_poses[:, 0, 0]
    assert torch.allclose(pelvis[:, [0, 2], 3], torch.zeros(len(single), 2), atol=1e-4)  # above the origin
    assert torch.allclose(pelvis[:, 0, 2], torch.zeros(len(single)), atol=1e-4)  # heading +Z


def test_tiny_synthetic_run_and_report(rr, tmp_path):
    out, cache = tmp_path / "out", tmp_path / "cache"
    base = [
        "--synthetic-minutes",
        "3",
        "--out",
        str(out),
        "--cache-dir",
        str(cache),
        "--num-samples",
        "2",
        "--limit-windows",
        "40",
    ]
    code = rr.main(
        ["run", *base, "--models", "0", "2", "4", "--baselines", "mean", "knn1", "--max-epochs", "1", *TINY]
    )
    assert code == 0
    results = {
        "methods": {p.stem: json.loads(p.read_text()) for p in (out / "pelvis" / "methods").glob("*.json")}
    }
    assert set(results["methods"]) == {"model0", "model2", "model4", "mean", "knn1"}
    for entry in results["methods"].values():
        m = entry["metrics"]["bandai"]  # the synthetic stand-in for the Bandai test split
        assert all(
            torch.isfinite(torch.tensor(m[k])) for k in ("mpjpe_cm", "legs_position_error_cm", "jitter_km_s3")
        )
    d = results["methods"]["model2"]["diversity"]
    assert d["apd_cm"] > 0 and d["best_of_s_mpjpe_cm"] <= d["sample_mpjpe_cm"] + 1e-6
    assert "diversity" not in results["methods"]["model0"]  # model 0 sees the whole body: nothing to sample

    doc = tmp_path / "doc.md"
    doc.write_text(f"intro\n{rr.BEGIN}\nold\n{rr.END}\noutro\n")
    figure = tmp_path / "fig.png"
    assert rr.main(["report", "--out", str(out), "--update-docs", str(doc), "--figure", str(figure)]) == 0
    text = doc.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "old" not in text
    assert "model 2 (head+hands, 16 frames)" in text and "8-NN, no history" in text
    assert figure.stat().st_size > 1000
    doc.write_text("no markers")
    assert rr.main(["report", "--out", str(out), "--update-docs", str(doc)]) == 2
    # a named block is written between its own markers; the main block is left as it is
    begin, end = rr.block_markers("long")
    doc.write_text(f"{rr.BEGIN}\nmain\n{rr.END}\n{begin}\nold\n{end}\n")
    assert rr.main(["report", "--out", str(out), "--update-docs", str(doc), "--block", "long"]) == 0
    text = doc.read_text()
    assert text.startswith(f"{rr.BEGIN}\nmain\n{rr.END}\n{begin}\n") and "old" not in text
    assert "model 2 (head+hands, 16 frames)" in text.split(begin)[1]
    assert rr.main(["report", "--out", str(out), "--update-docs", str(doc), "--block", "a b"]) == 2

    # diversity of a checkpoint, plain and conditioned on the observed head and hands
    model4 = out / "pelvis" / "model4" / "checkpoint.pt"
    args = ["diversity", *base, "--checkpoints", f"m4={model4}"]
    assert rr.main(args) == 0 and rr.main([*args, "--condition"]) == 0
    rows = json.loads((out / "pelvis" / "diversity.json").read_text())
    assert set(rows) == {"m4", "m4+conditioned"}
    plain, conditioned = (rows[k]["spread_vs_error"]["head_and_hands"] for k in ("m4", "m4+conditioned"))
    assert conditioned["error"] < plain["error"]  # the conditioned mean fits the observed joints better
    assert rr.main(["diversity", *base, "--checkpoints", "m4"]) == 2  # NAME=PATH expected


def test_per_frame_prediction(rr):
    """Shapes of the mean and of samples; predicting a subset of frames gives the same poses."""
    from hmdlib.models import build_model
    from hmdlib.training import RunConfig
    from tests.models._data import tiny_training_data

    data = tiny_training_data()
    config = RunConfig(
        setting=2, latent_dim=4, num_blocks=1, hidden_dim=16, sequence_channels=8, device="cpu"
    )
    model = build_model(config)
    pred = rr.predict_per_frame(model, data.test)
    assert pred.shape == (len(data.test), data.test.length, 22, 4, 4)
    samples = rr.predict_per_frame(
        model, data.test, num_samples=3, generator=torch.Generator().manual_seed(0)
    )
    assert samples.shape == (3, *pred.shape)
    first = rr.predict_per_frame(model, data.test, frames=[0, 20])
    assert torch.allclose(first, pred[:, [0, 20]], atol=1e-5)


@pytest.mark.real_data
def test_external_test_sets_load(rr, shared_data, tmp_path):
    args = rr.build_parser().parse_args(["run", "--data-dir", str(shared_data), "--out", str(tmp_path)])
    sets = rr.external_test_sets(args, "headset")
    assert set(sets) <= {"cmu", "amass"} and sets
    for windows in sets.values():
        assert len(windows) > 0 and windows.length == 64 and windows.frame == "headset"
