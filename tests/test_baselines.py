"""Baselines on a tiny periodic "walk" whose legs are a function of the arm swing (known to be learnable)."""

import math

import pytest
import torch

from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.data.windows import MotionWindows
from hmdlib.errors import ConfigError
from hmdlib.evaluation.baselines import (
    MeanPoseBaseline,
    MLPRegressorBaseline,
    NearestNeighbourBaseline,
    build_baseline,
    chordal_mean,
    headset_frame_transforms,
    history_indices,
)
from hmdlib.evaluation.metrics import evaluate_poses
from hmdlib.geometry import se3, so3
from hmdlib.skeleton import HEAD, HEAD_AND_HANDS

FPS = 30.0
SWING = {1: (0, 0.5, 0.0), 2: (0, 0.5, math.pi), 4: (0, 0.6, 1.0), 5: (0, 0.6, 1.0 + math.pi),
         16: (0, 0.4, math.pi), 17: (0, 0.4, 0.0), 18: (0, 0.3, math.pi), 19: (0, 0.3, 0.0)}  # fmt: skip
"""joint -> (axis index, amplitude rad, phase): legs swing in anti-phase with the arms, as in walking."""


def _walk(name: str, seconds: float, frequency: float, heading_rate: float, seed: int) -> MotionSequence:
    g = torch.Generator().manual_seed(seed)
    T = int(seconds * FPS)
    t = torch.arange(T, dtype=torch.float64) / FPS
    phase = 2 * math.pi * frequency * t + float(torch.rand((), generator=g)) * 2 * math.pi
    phi = torch.zeros(T, 22, 3, dtype=torch.float64)
    for j, (axis, amplitude, offset) in SWING.items():
        phi[:, j, axis] = amplitude * torch.sin(phase + offset)
    phi[:, 16, 2] += 1.2  # arms down
    phi[:, 17, 2] -= 1.2
    heading = heading_rate * t
    phi[:, 0, 1] = heading
    local = so3.exp(phi)
    step = 0.9 * torch.stack([torch.sin(heading), torch.zeros_like(t), torch.cos(heading)], -1) / FPS
    root = torch.cumsum(step, 0) + torch.tensor([0.0, 0.93, 0.0], dtype=torch.float64)
    root[:, 1] += 0.02 * torch.cos(2 * phase)
    return MotionSequence(
        name=name,
        local_rotations=local.float(),
        root_position=root.float(),
        fps=FPS,
        provenance=Provenance(source="test", dataset="test", licence="MIT", source_fps=FPS),
    )


@pytest.fixture(autouse=True)
def _one_thread():
    # tiny tensors: threads only add contention on a shared machine
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data():
    train_seqs = [_walk(f"train{i}", 12.0, 0.8 + 0.15 * i, 0.1 * (i - 2), seed=i) for i in range(5)]
    val_seqs = [_walk("val", 6.0, 0.95, 0.05, seed=10)]
    test_seqs = [_walk("test", 6.0, 1.05, -0.05, seed=11)]
    return (
        MotionWindows.from_sequences(train_seqs, length=16, stride=4),
        MotionWindows.from_sequences(val_seqs, length=16, stride=4),
        MotionWindows.from_sequences(test_seqs, length=64, stride=16),
    )


def _truth(windows) -> torch.Tensor:
    return torch.cat([b.global_poses for b in windows.iterate(64)])


def test_helpers():
    idx = history_indices(5, 3)
    assert idx.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]
    R = so3.exp(torch.tensor([[0.0, 0.2, 0.0], [0.0, -0.2, 0.0]], dtype=torch.float64))
    assert chordal_mean(R, 0) == pytest.approx(torch.eye(3, dtype=torch.float64), abs=1e-12)
    head = se3.from_rotation_translation(
        so3.exp(torch.tensor([0.0, 0.7, 0.0])), torch.tensor([1.0, 1.6, -2.0])
    )
    C = headset_frame_transforms(head)
    moved = C @ head
    assert moved[:3, 3] == pytest.approx(torch.tensor([0.0, 1.6, 0.0]), abs=1e-6)
    assert moved[:3, :3] == pytest.approx(torch.eye(3), abs=1e-6)


def test_mean_pose_is_constant_in_the_head_frame_and_tracks_the_head(data):
    train, _, test = data
    base = MeanPoseBaseline().fit(train)
    pred = base.predict(test)
    truth = _truth(test)
    assert pred.shape == truth.shape == (len(test), 64, 22, 4, 4)
    assert se3.translation(pred[..., HEAD, :, :]) == pytest.approx(
        se3.translation(truth[..., HEAD, :, :]), abs=1e-4
    )
    C = headset_frame_transforms(truth[..., HEAD, :, :])
    canonical = (
        C[..., None, :, :] @ pred
    )  # the same pose in every frame's headset frame, up to the head height
    relative = canonical[..., :3, 3] - canonical[..., HEAD : HEAD + 1, :3, 3]
    assert relative - relative[:1, :1] == pytest.approx(torch.zeros_like(relative), abs=1e-4)
    rotations = canonical[..., :3, :3]
    assert rotations - rotations[:1, :1] == pytest.approx(torch.zeros_like(rotations), abs=1e-4)


@pytest.mark.parametrize("history", [1, 16])
def test_knn_and_mlp_beat_the_mean_pose_on_held_out_motion(data, history):
    train, val, test = data
    truth = _truth(test)
    mean = evaluate_poses(MeanPoseBaseline().fit(train).predict(test), truth)
    knn = evaluate_poses(NearestNeighbourBaseline(k=4, history=history).fit(train).predict(test), truth)
    mlp_model = MLPRegressorBaseline(history=history, width=64, depth=2, batch_size=64, max_epochs=12, seed=1)
    mlp = evaluate_poses(mlp_model.fit(train, val).predict(test), truth)
    assert knn["legs_position_error_cm"] < 0.6 * mean["legs_position_error_cm"]
    assert mlp["legs_position_error_cm"] < 0.6 * mean["legs_position_error_cm"]
    assert mlp["mpjre_deg"] < mean["mpjre_deg"]
    assert len(mlp_model.history_log) >= 1 and "validation_loss" in mlp_model.history_log[0]


def test_mlp_is_deterministic_by_seed(data):
    train, val, test = data
    batch = test.batch(torch.tensor([0]))
    kw = dict(width=32, depth=1, max_epochs=2)
    a = MLPRegressorBaseline(seed=3, **kw).fit(train, val).predict_batch(batch)
    b = MLPRegressorBaseline(seed=3, **kw).fit(train, val).predict_batch(batch)
    c = MLPRegressorBaseline(seed=4, **kw).fit(train, val).predict_batch(batch)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_prediction_uses_only_head_and_hands(data):
    train, _, test = data
    base = NearestNeighbourBaseline(k=2).fit(train)
    batch = test.batch(torch.tensor([0, 1]))
    ref = base.predict_batch(batch)
    others = [j for j in range(22) if j not in HEAD_AND_HANDS]
    batch.global_poses[..., others, :3, 3] += 5.0  # scramble everything the headset does not see
    assert torch.equal(base.predict_batch(batch), ref)
    batch.global_poses[..., 40:, HEAD, 1, 3] += 0.3  # later frames never affect earlier predictions
    out = base.predict_batch(batch)
    assert torch.equal(out[:, :40], ref[:, :40])


def test_pelvis_frame_canonicalises_at_the_pelvis_of_each_frame(data):
    """frame="pelvis": inputs relative to the true pelvis of frame t (the paper's frame), so the
    prediction moves with the pelvis, not with the head; it stays in the window's frame."""
    from hmdlib.data.preprocess import canonical_transforms

    train, _, test = data
    base = NearestNeighbourBaseline(k=2, frame="pelvis").fit(train)
    batch = test.batch(torch.tensor([0, 1]))
    frames = torch.arange(batch.global_poses.shape[1])
    _, C = base._frame_inputs(batch.global_poses, frames)
    torch.testing.assert_close(C, canonical_transforms(batch.global_poses, "pelvis", True))
    out = base.predict_batch(batch)
    assert out.shape == batch.global_poses.shape
    assert not torch.allclose(out, NearestNeighbourBaseline(k=2).fit(train).predict_batch(batch))
    # a rigid motion of the whole window (yaw and shift) moves the prediction with it (k-NN can swap a
    # neighbour on a near-tie after the rounding of the transform: compare the share of matching entries)
    G = se3.from_rotation_translation(
        torch.tensor([[0.6, 0.0, 0.8], [0.0, 1.0, 0.0], [-0.8, 0.0, 0.6]]), torch.tensor([1.0, 0.0, -2.0])
    )
    batch.global_poses = G @ batch.global_poses
    close = torch.isclose(base.predict_batch(batch), G @ out, atol=1e-4, rtol=1e-4)
    assert close.double().mean() > 0.99
    with pytest.raises(ConfigError, match="frame"):
        MeanPoseBaseline(frame="world")
    with pytest.raises(ConfigError, match="canonicalize='frame'"):
        NearestNeighbourBaseline(frame="pelvis", canonicalize="window")
    assert "frame='pelvis'" in repr(base)


def test_training_frames_are_deduplicated(data):
    train, _, _ = data
    base = NearestNeighbourBaseline(k=1).fit(train)
    covered = torch.unique((train.sequence_offsets[train.window_sequence] + train.window_start)[:, None]
                           + torch.arange(16)[None])  # fmt: skip
    assert len(base.database) == len(covered)


def test_bad_arguments():
    with pytest.raises(ConfigError, match="unknown baseline"):
        build_baseline("transformer")
    with pytest.raises(ConfigError, match="history"):
        NearestNeighbourBaseline(history=0)
    with pytest.raises(ConfigError, match="fit"):
        MeanPoseBaseline().predict_batch(None)
    assert isinstance(build_baseline("knn", k=3), NearestNeighbourBaseline)


def test_cli_evaluates_a_baseline_and_writes_json(tmp_path, capsys):
    import json

    from hmdlib.cli import main

    out = tmp_path / "result.json"
    argv = ["evaluate", "--baseline", "mean", "--minutes", "6", "--cache-dir", str(tmp_path / "cache")]
    assert main([*argv, "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "position_error_cm" in printed and str(out) in printed
    payload = json.loads(out.read_text())
    assert payload["metrics"]["mpjpe_cm"] > 0 and payload["data"]["window_length"] == 64
    assert len(payload["per_joint"]["position_cm"]) == 22
    assert not list(tmp_path.glob(".result.json.*"))  # no temporary file left behind


@pytest.mark.parametrize("name", ["mean", "knn", "mlp"])
def test_a_fitted_baseline_saves_and_loads_with_the_same_predictions(name, tmp_path):
    from hmdlib.data import prepare_synthetic
    from hmdlib.evaluation import baseline_from_state, build_baseline

    data = prepare_synthetic(minutes=2, seed=0, cache_dir=tmp_path)
    kwargs = {"mlp": {"width": 16, "depth": 1, "max_epochs": 1, "history": 4}, "knn": {"k": 2}}.get(name, {})
    fitted = build_baseline(name, frame="pelvis", **kwargs).fit(data.train)
    torch.save(fitted.state(), tmp_path / "baseline.pt")
    loaded = baseline_from_state(torch.load(tmp_path / "baseline.pt", weights_only=True))
    batch = data.test.batch(torch.arange(3))
    assert repr(loaded) == repr(fitted)
    assert torch.equal(loaded.predict_batch(batch), fitted.predict_batch(batch))
    with pytest.raises(ConfigError, match="fit"):
        build_baseline(name).state()


@pytest.mark.parametrize("name", ["mean", "knn", "mlp"])
def test_a_baseline_file_round_trips_atomically(name, data, tmp_path):
    from hmdlib.evaluation import BASELINE_FORMAT, load_baseline, save_baseline

    train, val, test = data
    kwargs = {"mlp": {"width": 16, "depth": 1, "max_epochs": 1, "history": 4}, "knn": {"k": 2}}.get(name, {})
    fitted = build_baseline(name, frame="pelvis", **kwargs).fit(train, val)
    path = save_baseline(fitted, tmp_path / "sub" / "baseline.pt", metadata={"trained_on": "abc"})
    assert path.is_file() and not list(path.parent.glob(".baseline.pt.*"))  # atomic: no temporary left
    assert torch.load(path, weights_only=True)["format"] == BASELINE_FORMAT
    loaded = load_baseline(path)
    batch = test.batch(torch.arange(2))
    assert repr(loaded) == repr(fitted) and loaded.frame == "pelvis"
    assert torch.equal(loaded.predict_batch(batch), fitted.predict_batch(batch))
    assert loaded.metadata == {"trained_on": "abc"}


def test_a_wrong_or_corrupt_baseline_file_is_a_clear_error(data, tmp_path):
    from hmdlib.checkpoint_io import save_checkpoint
    from hmdlib.errors import CheckpointError
    from hmdlib.evaluation import load_baseline, save_baseline

    train, _, _ = data
    with pytest.raises(CheckpointError, match="does not exist"):
        load_baseline(tmp_path / "absent.pt")
    good = save_baseline(NearestNeighbourBaseline(k=2).fit(train), tmp_path / "good.pt")
    (tmp_path / "truncated.pt").write_bytes(good.read_bytes()[:300])
    with pytest.raises(CheckpointError, match=r"truncated.pt cannot be read"):
        load_baseline(tmp_path / "truncated.pt")
    (tmp_path / "text.pt").write_text("not a torch file")
    with pytest.raises(CheckpointError, match=r"text.pt cannot be read"):
        load_baseline(tmp_path / "text.pt")
    save_checkpoint(tmp_path / "model.pt", {"format": "hmdlib-checkpoint-v1", "model_state": {}})
    with pytest.raises(CheckpointError, match=r"model.pt is not an hmdlib baseline .*'hmdlib-checkpoint-v1'"):
        load_baseline(tmp_path / "model.pt")
    payload = torch.load(good, weights_only=True)
    del payload["state"]["fitted"]["database"]
    save_checkpoint(tmp_path / "damaged.pt", payload)
    with pytest.raises(CheckpointError, match=r"damaged.pt holds an invalid baseline state.*database"):
        load_baseline(tmp_path / "damaged.pt")
    with pytest.raises(ConfigError, match="fit"):
        save_baseline(MeanPoseBaseline(), tmp_path / "unfitted.pt")
    assert not (tmp_path / "unfitted.pt").exists()
