"""The dropout study's conclusions, checked over every test window of two tiny models trained here (about a
minute of CPU time; 2-5 minutes on the loaded 2-core machine): with a hand lost for 2 s the model trained with a validity mask and
dropouts beats "hold the last hand pose" with the same model trained without one, on average and on most
examples, and its posterior spreads more, for the legs and above all for the lost wrist, than when both hands
are tracked. The functions are those of examples/dropout_study.py, which makes docs/headset.md's table.
"""

from __future__ import annotations

import functools
import importlib.util

import pytest
import torch

from hmdlib.data import prepare_synthetic
from hmdlib.training import RunConfig, train
from tests.conftest import ROOT

TINY = dict(
    setting=2, latent_dim=8, num_blocks=1, hidden_dim=64, sequence_channels=32, frame="headset", max_epochs=12,
    patience=0, batch_size=64, lr=2e-3, device="cpu", data_minutes=5.0,
)  # fmt: skip


def study():
    spec = importlib.util.spec_from_file_location("dropout_study", ROOT / "examples" / "dropout_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@functools.cache
def models():
    """(synthetic data, the model without a mask, the masked model trained with dropouts)."""
    data = prepare_synthetic(TINY["data_minutes"], 0, "headset")
    held = train(RunConfig(**TINY), data).model
    masked = train(RunConfig(**TINY, input_mask=True, dropout_rate=0.5, dropout_head_only=0.1), data).model
    return data, held, masked


@functools.cache
def rows():
    data, held, masked = models()
    return {r["scenario"]: r for r in study().dropout_rows(held, masked, data.test, samples=6)}


def test_scenarios_lose_the_stated_frames():
    index, validity, lost = study().scenario_validity("one hand 0.5 s", 3, 64)
    assert index.tolist() == [0, 1, 2, 0, 1, 2] and lost[0] == (20,) and lost[3] == (21,)
    assert (~validity[0, :, 1]).nonzero()[:, 0].tolist() == list(range(49, 64)) and validity[0, :, 2].all()
    _, validity, lost = study().scenario_validity("head only", 2, 64)
    assert not validity[..., 1:].any() and validity[..., 0].all() and lost == [(20, 21)] * 2
    with pytest.raises(ValueError, match="scenario must be one of"):
        study().scenario_validity("one hand 1 s", 2, 64)


@pytest.mark.parametrize("scenario", ["one hand 2 s", "both hands 2 s"])
def test_the_mask_beats_holding_the_last_pose_after_2_s(scenario):
    r = rows()[scenario]
    held, masked = r["per_example"]["held"], r["per_example"]["masked"]
    assert r["examples"] >= 100
    assert r["masked_mpjpe"] < r["held_mpjpe"] and r["masked_legs"] < r["held_legs"]
    assert (masked < held).float().mean() > 0.6  # on most examples, not one pick


def test_holding_costs_more_the_longer_the_hand_is_lost():
    r = rows()
    assert r["tracked"]["held_mpjpe"] < r["one hand 0.5 s"]["held_mpjpe"] < r["one hand 2 s"]["held_mpjpe"]


def test_the_posterior_spreads_when_a_hand_is_lost():
    r = rows()
    tracked = r["tracked"]["per_example"]["spread_legs"].repeat(2)  # one-hand rows: every window twice
    lost = r["one hand 2 s"]["per_example"]["spread_legs"]
    assert lost.mean() > tracked.mean() and (lost > tracked).float().mean() > 0.6
    assert r["one hand 2 s"]["spread_lost_wrist"] > r["tracked"]["spread_tracked_wrist"]
    assert r["head only"]["spread_legs"] > r["tracked"]["spread_legs"]
    assert torch.isfinite(r["head only"]["per_example"]["masked"]).all()


REAL_CLIPS = [f"dataset-2_{m}_{s}_001.bvh" for m in ("walk", "walk-turn-left", "wave-left-hand", "wave-right-hand")
              for s in ("active", "normal", "elderly")]  # fmt: skip


@pytest.mark.real_data
def test_the_mask_beats_holding_the_last_pose_on_real_motion(shared_data):
    """Real motion (Bandai Namco, 12 clips: walking, turning, waving a hand), every 64-frame window in the
    headset frame, scored with the tiny synthetic-trained models. Both are far from this motion (about
    11-13 cm tracked), and the masked one is the worse of the two there when tracked; after 2 s it is the
    better on average, and a 2 s loss costs it less than it costs hold-last on most examples."""
    from hmdlib.data.datasets import load_source
    from hmdlib.data.windows import MotionWindows

    folder = shared_data / "bandai" / "dataset-2"
    sequences = [
        load_source(folder / name, "bandai", min_frames=None)
        for name in REAL_CLIPS
        if (folder / name).is_file()
    ]
    if len(sequences) < 6:
        pytest.skip(f"fewer than 6 of the Bandai clips {REAL_CLIPS} under {folder}")
    windows = MotionWindows.from_sequences(sequences, 64, frame="headset")
    _, held, masked = models()
    tracked, r = study().dropout_rows(held, masked, windows, samples=2, scenarios=("tracked", "one hand 2 s"))
    assert r["examples"] >= 100
    assert r["masked_mpjpe"] < r["held_mpjpe"] and r["masked_legs"] < r["held_legs"]
    cost_masked = r["per_example"]["masked"] - tracked["per_example"]["masked"].repeat(2)
    cost_held = r["per_example"]["held"] - tracked["per_example"]["held"].repeat(2)
    assert cost_masked.mean() < cost_held.mean() and (cost_masked < cost_held).float().mean() > 0.55
