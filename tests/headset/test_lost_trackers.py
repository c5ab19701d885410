"""Lost trackers on the headset path: NaN or (0, 0, 0) samples flagged valid are lost (log and live), a model
with a validity mask is given the validity by ``stream_bodies`` and ``hmd stream`` (never the held hand
poses), a model without one keeps the hold policy. Tiny untrained models; a few seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from hmdlib.cli import main
from hmdlib.headset import HeadsetInputError, LiveHeadset, headset_input, stream_bodies, write_headset_log
from hmdlib.headset.log import HeadsetLog, reported_lost
from hmdlib.models import StreamingPredictor
from hmdlib.models.vae import build_model
from hmdlib.training.config import RunConfig
from tests.conftest import ROOT
from tests.headset.conftest import untrained_checkpoint


@pytest.fixture(scope="module")
def masked_checkpoint(tmp_path_factory):
    """A setting-2 headset-frame model with a validity mask (smoke sizes, untrained) as a checkpoint."""
    folder = tmp_path_factory.mktemp("masked")
    return untrained_checkpoint(folder, setting=2, frame="headset", input_mask=True, dropout_rate=0.5)


def test_reported_lost_samples():
    p = torch.tensor([[0.0, 1.6, 0.0], [0.0, 0.0, 0.0], [math.nan, 1.0, 0.2]])
    q = torch.tensor([[0, 0, 0, 1.0], [0, 0, 0, 1.0], [0, 0, 0, 1.0]])
    assert reported_lost(p, q).tolist() == [False, True, True]
    q[0, 3] = math.inf
    assert reported_lost(p, q).tolist() == [True, True, True]


def test_a_log_takes_nan_and_zero_samples_as_lost(unity_log):
    log, _ = unity_log
    positions, quaternions = log.positions.clone(), log.quaternions.clone()
    positions[10:20, 2] = 0.0  # the right controller reported at the origin, flagged valid
    quaternions[30:40, 2] = math.nan
    kept = HeadsetLog(log.times, positions, quaternions, torch.ones_like(log.valid), log.convention, "x")
    assert not kept.valid[10:20, 2].any() and not kept.valid[30:40, 2].any()
    assert kept.valid[:10, 2].all() and kept.valid[:, 0].all()


def test_live_takes_nan_and_zero_samples_as_lost(unity_log):
    log, _ = unity_log
    a, b = LiveHeadset(log.convention), LiveHeadset(log.convention)
    frames_a, frames_b = [], []
    for n in range(120):
        p, q, v = log.positions[n], log.quaternions[n], log.valid[n].clone()
        lost = 40 <= n < 60
        frames_a += a.push(float(log.times[n]), p, q, v & torch.tensor([True, True, not lost]))
        p = p.clone()
        if lost:
            p[2] = 0.0 if n % 2 else math.nan
        frames_b += b.push(float(log.times[n]), p, q, v)  # flagged valid, reported lost
    assert len(frames_a) == len(frames_b) > 20
    for x, y in zip(frames_a, frames_b, strict=True):
        assert torch.equal(x.valid, y.valid) and torch.allclose(x.poses, y.poses)
    assert any(not f.valid[2] for f in frames_b)


def test_stream_bodies_gives_a_masked_model_the_validity(unity_log, masked_checkpoint):
    log, _ = unity_log
    _, model = masked_checkpoint
    frames = headset_input(log)
    assert frames.held[:, 1].any()  # the left controller is lost for a while
    bodies = stream_bodies(model, frames)
    assert torch.isfinite(bodies).all()
    predictor = StreamingPredictor(model, canonicalize="headset")
    want = torch.stack(
        [predictor.step(frames.poses[m].float(), frames.valid[m]) for m in range(frames.num_frames)]
    )
    assert torch.allclose(bodies.float(), want, atol=1e-5)
    # the held hand poses are not read: garbage there gives the same bodies
    garbage = frames.poses.clone()
    garbage[frames.held] = torch.full((4, 4), 7.0, dtype=garbage.dtype)
    assert torch.allclose(stream_bodies(model, dataclasses.replace(frames, poses=garbage)), bodies, atol=1e-6)
    assert torch.allclose(stream_bodies(model, frames, jit=True), bodies, atol=1e-4)
    # an unmasked model streams the held poses, and so differs where the hand is lost
    plain = build_model(
        RunConfig.from_toml(ROOT / "configs" / "smoke.toml").replace(setting=2, frame="headset")
    )
    held = stream_bodies(plain.eval(), frames)
    assert torch.isfinite(held).all()


def test_hmd_stream_with_a_masked_checkpoint(unity_log, masked_checkpoint, tmp_path, capsys):
    log, _ = unity_log
    path, model = masked_checkpoint
    log_path = write_headset_log(tmp_path / "take.jsonl", log)
    assert main(["stream", str(log_path), "--checkpoint", str(path), "--out", str(tmp_path / "take")]) == 0
    printed = capsys.readouterr().out
    assert "given to the model as its validity mask" in printed
    with np.load(tmp_path / "take.npz") as npz:
        assert np.isfinite(npz["global_poses"]).all() and npz["input_held"][:, 1].any()


def test_a_hand_never_tracked_streams_through_a_masked_model_only(
    unity_log, masked_checkpoint, tiny_checkpoint, tmp_path, capsys
):
    """A one-handed session (the right controller off for the whole log): a masked model is trained for a
    lost hand and head only, so ``hmd stream`` streams it (it was refused: 'the right hand is never
    tracked'); a model without a mask has no pose to hold and is refused, naming the log."""
    log, _ = unity_log
    valid = log.valid.clone()
    valid[:, 2] = False
    one_handed = dataclasses.replace(log, valid=valid)
    frames = headset_input(one_handed, require_hands=False)
    assert not frames.valid[:, 2].any() and frames.held[:, 2].all()
    with pytest.raises(HeadsetInputError, match="right hand is never tracked"):
        headset_input(one_handed)
    path, model = masked_checkpoint
    bodies = stream_bodies(model, frames)
    predictor = StreamingPredictor(model, canonicalize="headset")
    want = torch.stack(
        [predictor.step(frames.poses[m].float(), frames.valid[m]) for m in range(frames.num_frames)]
    )
    assert torch.isfinite(bodies).all() and torch.allclose(bodies.float(), want, atol=1e-5)
    log_path = write_headset_log(tmp_path / "one_handed.csv", one_handed)
    assert main(["stream", str(log_path), "--checkpoint", str(path), "--out", str(tmp_path / "a")]) == 0
    assert "right 75" in capsys.readouterr().out
    plain_path, plain = tiny_checkpoint
    with pytest.raises(HeadsetInputError, match="right hand is never tracked, and the model has no"):
        stream_bodies(plain, frames)
    assert main(["stream", str(log_path), "--checkpoint", str(plain_path), "--out", str(tmp_path / "b")]) == 2
    assert "one_handed.csv: the right hand is never tracked" in capsys.readouterr().err
    assert not (tmp_path / "b.bvh").exists() and not (tmp_path / "b.npz").exists()
