"""Lost trackers in the models: the validity mask (hmdlib.models.input_mask), a model that reads it, the
training-time dropouts (hmdlib.training.dropout), predict with a mask or the hold policy, and
StreamingPredictor with ``valid`` (eager and jit, model frame and world frame) against predict. Tiny random
models; a few seconds.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch

from hmdlib.data.preprocess import canonical_transforms
from hmdlib.errors import ConfigError, StreamingInputError
from hmdlib.geometry import se3
from hmdlib.models import StreamingPredictor, build_model, predict
from hmdlib.models.input_mask import hold_last_valid_poses, mask_features, with_validity
from hmdlib.models.predict import held_batch, predict_frames
from hmdlib.skeleton import HEAD_AND_HANDS
from hmdlib.training import RunConfig, train
from hmdlib.training.dropout import draw_validity
from tests.models._data import tiny_data, tiny_training_data
from tests.models.test_streaming_inputs import TINY

MASKED = dict(input_mask=True, dropout_rate=0.5, dropout_head_only=0.1)


@functools.lru_cache(maxsize=8)
def tiny_model(setting: int, masked: bool, frame: str = "headset"):
    extra = MASKED if masked else {}
    return build_model(
        RunConfig(setting=setting, frame=frame, seed=setting, **TINY, **extra), load_decoder=False
    ).eval()


def window_validity(length: int = 64, left=(20, 50), right=(30, 34)) -> torch.Tensor:
    """[1, L, 3]: the left hand lost over frames left[0]..left[1]-1, the right one over right[0]..right[1]-1."""
    v = torch.ones(1, length, 3, dtype=torch.bool)
    v[0, left[0] : left[1], 1] = False
    v[0, right[0] : right[1], 2] = False
    return v


# -- the mask ------------------------------------------------------------------------------------------------
def test_mask_features_zero_the_lost_joints_and_append_the_flags():
    f = torch.randn(5, 3, 12)
    f[1, 2] = math.nan  # a lost hand's garbage is never read
    valid = torch.ones(5, 3, dtype=torch.bool)
    valid[1, 2] = False
    valid[3, 1:] = False
    out = mask_features(f, valid)
    assert out.shape == (5, 39) and torch.isfinite(out).all()
    assert torch.equal(out[:, 36:], valid.float())
    assert torch.equal(out[1, 24:36], torch.zeros(12)) and torch.equal(out[3, 12:36], torch.zeros(24))
    assert torch.equal(out[0, :36], f[0].flatten())
    assert torch.equal(mask_features(f[:1], None), mask_features(f[:1], torch.ones(1, 3, dtype=torch.bool)))
    # the zero features are those of the all-zero "pose" the streaming paths store for a lost joint
    assert torch.equal(se3.to_features(torch.zeros(4, 4)), torch.zeros(12))


@pytest.mark.parametrize("setting", [1, 2])
def test_masked_model_reads_39_numbers_a_frame_and_the_unmasked_one_refuses_a_lost_joint(setting):
    masked, plain = tiny_model(setting, True), tiny_model(setting, False)
    batch = tiny_data(frame="headset").test.batch(torch.arange(2))
    L = batch.length
    assert masked.encoder_inputs(batch).shape[-1] == 39 and plain.encoder_inputs(batch).shape[-1] == 36
    all_valid = torch.ones(2, L, 3, dtype=torch.bool)
    assert torch.equal(masked.encoder_inputs(with_validity(batch, all_valid)), masked.encoder_inputs(batch))
    lost = all_valid.clone()
    lost[:, -10:, 1] = False
    a, b = masked.encode(with_validity(batch, lost)).loc, masked.encode(batch).loc
    assert torch.isfinite(a).all() and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="takes no validity mask"):
        plain.encoder_inputs(with_validity(batch, lost))


def test_with_validity_names_bad_masks():
    batch = tiny_data(frame="headset").test.batch(torch.arange(2))
    with pytest.raises(ValueError, match="bool tensor"):
        with_validity(batch, torch.ones(2, 64, 3))
    with pytest.raises(ValueError, match=r"shape \[B, L, 3\]"):
        with_validity(batch, torch.ones(2, 64, 2, dtype=torch.bool))
    v = torch.ones(2, 64, 3, dtype=torch.bool)
    v[1, -1, 0] = False
    with pytest.raises(ValueError, match="head must be tracked"):
        with_validity(batch, v)


def test_hold_last_valid_poses_holds_the_last_tracked_pose():
    poses = torch.arange(6.0).reshape(6, 1, 1, 1).expand(6, 2, 4, 4)
    valid = torch.tensor([[0, 1], [1, 1], [0, 1], [0, 0], [1, 0], [0, 0]], dtype=torch.bool)
    held = hold_last_valid_poses(poses, valid)[:, :, 0, 0]
    assert held.tolist() == [[1, 0], [1, 1], [1, 2], [1, 2], [4, 2], [4, 2]]
    batched = hold_last_valid_poses(poses.expand(3, 6, 2, 4, 4), valid.expand(3, 6, 2))
    assert torch.equal(batched[1, :, :, 0, 0], held)


# -- config and training -------------------------------------------------------------------------------------
def test_config_fields_are_opt_in_and_checked():
    old = RunConfig(setting=2)
    assert old.identity_hash() == RunConfig.from_dict({"setting": 2}).identity_hash()
    assert "input_mask" not in old.to_dict() or old.input_mask is False
    assert RunConfig(setting=2, input_mask=True).identity_hash() != old.identity_hash()
    with pytest.raises(ConfigError, match="input_mask"):
        RunConfig(setting=0, input_mask=True)
    with pytest.raises(ConfigError, match="dropout_rate.*needs input_mask"):
        RunConfig(setting=2, dropout_rate=0.5)
    with pytest.raises(ConfigError, match="dropout_head_only.*probability"):
        RunConfig(setting=2, input_mask=True, dropout_head_only=1.5)


def test_dropout_masks_are_seeded_and_have_the_stated_rates():
    config = RunConfig(
        setting=2, input_mask=True, dropout_rate=0.5, dropout_both_hands=0.25, dropout_head_only=0.1
    )
    v = draw_validity(config, 40000, 16, torch.Generator().manual_seed(0))
    assert torch.equal(v, draw_validity(config, 40000, 16, torch.Generator().manual_seed(0)))
    assert v[..., 0].all()  # the head is never dropped
    lost = ~v[..., 1:]
    any_lost = lost.any(1)  # [B, 2]
    head_only = lost.all(1).all(1)
    # P(head only) = 0.1 + 0.9 * 0.5 * 0.25 / 3 (a long loss of both hands); P(any loss) = 0.1 + 0.9 * 0.5
    assert abs(head_only.float().mean() - (0.1 + 0.9 * 0.5 * 0.25 / 3)) < 0.01
    assert abs(any_lost.any(1).float().mean() - 0.55) < 0.01
    lengths = lost.sum(1)[any_lost]
    assert set(lengths.unique().tolist()) == set(range(1, 17))  # short and long runs
    # every loss is one run of consecutive frames
    changes = (lost[:, 1:] != lost[:, :-1]).sum(1)
    assert (changes <= 2).all()
    per_frame = RunConfig(setting=1, input_mask=True, dropout_rate=0.3)
    w = draw_validity(per_frame, 20000, 16, torch.Generator().manual_seed(1))
    assert w[..., 0].all() and abs((~w[..., 1:]).any(-1).float().mean() - 0.3) < 0.01


@pytest.mark.parametrize("setting", [1, 2])
def test_masked_training_step_learns_from_dropped_batches(setting):
    config = RunConfig(
        setting=setting, max_epochs=2, patience=0, batch_size=8, device="cpu", **TINY, **MASKED
    )
    result = train(config, tiny_training_data())
    assert (
        result.model.input_mask
        and result.model.encoder_inputs(tiny_training_data().train.batch(torch.arange(2))).shape[-1] == 39
    )
    losses = [h["train_loss"] for h in result.history] + [h["val_loss"] for h in result.history]
    assert all(math.isfinite(x) for x in losses)
    again = train(config, tiny_training_data())  # seeded: the same masks, the same weights
    for a, b in zip(result.model.parameters(), again.model.parameters(), strict=True):
        assert torch.equal(a, b)


# -- predict -------------------------------------------------------------------------------------------------
def test_predict_holds_lost_hands_for_an_unmasked_model_and_masks_them_for_a_masked_one():
    test = tiny_data(frame="headset").test.subset(torch.arange(1))
    validity = window_validity()
    plain, masked = tiny_model(2, False), tiny_model(2, True)
    held = held_batch(test.batch(torch.arange(1)), validity)
    hands = held.global_poses[0, :, list(HEAD_AND_HANDS)]
    assert torch.equal(hands[20:50, 1], hands[19, 1].expand(30, 4, 4))
    out = predict(plain, test, validity=validity)
    assert not torch.equal(out, predict(plain, test))
    assert torch.equal(out[:, :20], predict(plain, test)[:, :20])  # before the loss: as tracked
    got = predict(masked, test, validity=validity)
    assert torch.isfinite(got).all() and not torch.allclose(got, predict(masked, test))
    with pytest.raises(ValueError, match=r"predict: validity must have shape \[1, 64, 3\]"):
        predict(masked, test, validity=validity[:, :10])
    bad = validity.clone()
    bad[0, 5, 0] = False
    with pytest.raises(ValueError, match="head"):
        predict(masked, test, validity=bad)


# -- streaming -----------------------------------------------------------------------------------------------
def _stream(predictor, poses, validity, garbage=None):
    out = []
    for t in range(poses.shape[0]):
        frame = poses[t].clone()
        v = validity[t]
        if garbage is not None:
            frame[~v] = garbage
        out.append(predictor.step(frame, v))
    return torch.stack(out)


@pytest.mark.parametrize("setting", [1, 2])
@pytest.mark.parametrize("masked", [True, False])
@pytest.mark.parametrize("jit", [False, True])
def test_streaming_with_lost_hands_equals_predict(setting, masked, jit):
    """World coordinates (canonicalize='headset'): the stream of a window with lost hands gives predict's
    bodies with the same validity (the mask, or the held poses), whatever the lost hands' values."""
    test = tiny_data(frame="headset").test.subset(torch.arange(1))
    validity = window_validity()
    model = tiny_model(setting, masked)
    want = predict(model, test, validity=validity)[0]
    poses = test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)].contiguous()
    for garbage in (math.nan, 0.0, 123.0):
        got = _stream(StreamingPredictor(model, jit=jit, canonicalize="headset"), poses, validity[0], garbage)
        assert torch.isfinite(got).all()
        assert (got - want).abs().max() < 1e-4, garbage


@pytest.mark.parametrize("jit", [False, True])
def test_nan_and_zero_position_count_as_lost(jit):
    test = tiny_data(frame="headset").test
    poses = test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)].contiguous()
    model = tiny_model(2, True)
    flagged, implicit = (StreamingPredictor(model, jit=jit, canonicalize="headset") for _ in range(2))
    for t in range(12):
        frame = poses[t].clone()
        valid = torch.tensor([True, t < 4, t < 8])
        if t >= 4:
            frame[1] = math.nan  # NaN, flagged tracked
        if t >= 8:
            frame[2, :3, 3] = 0.0  # the (0, 0, 0) some runtimes report
        a = flagged.step(poses[t], valid)
        b = implicit.step(frame, torch.ones(3, dtype=torch.bool))
        assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(StreamingInputError, match="NaN or inf"):  # without valid: strict, as before
        implicit.step(frame)


def test_model_frame_stream_with_features_and_a_mask():
    """canonicalize=None: poses or features, eager and jit, agree with a lost hand."""
    model = tiny_model(2, True, "pelvis")
    poses = tiny_data().test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)].contiguous()
    validity = window_validity()[0]
    eager = _stream(StreamingPredictor(model), poses, validity, math.nan)
    jit = _stream(StreamingPredictor(model, jit=True), poses, validity, math.nan)
    features = StreamingPredictor(model)
    feat = torch.stack([features.step(se3.to_features(poses[t]), validity[t]) for t in range(64)])
    assert (eager - jit).abs().max() < 1e-4 and (eager - feat).abs().max() < 1e-5


def test_bad_validity_is_a_named_error_and_leaves_the_state():
    poses = tiny_data(frame="headset").test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)]
    masked = StreamingPredictor(tiny_model(2, True), canonicalize="headset")
    masked.step(poses[0])
    state = masked._history.buffer.clone(), masked._history.count
    for valid, match in (
        (torch.ones(3), "bool tensor"),
        (torch.ones(2, dtype=torch.bool), r"bool tensor \[3\]"),
        ([True, 1, True], "3 bools"),
        ("yes", "3 bools"),
        (torch.tensor([False, True, True]), r"head_and_hands\[0\] \(head\) is not tracked"),
    ):
        with pytest.raises(StreamingInputError, match=match):
            masked.step(poses[1], valid)
        assert torch.equal(masked._history.buffer, state[0]) and masked._history.count == state[1]
    lost_head = poses[1].clone()
    lost_head[0] = math.nan
    with pytest.raises(StreamingInputError, match="head"):
        masked.step(lost_head, torch.ones(3, dtype=torch.bool))
    plain = StreamingPredictor(tiny_model(2, False), canonicalize="headset")
    with pytest.raises(StreamingInputError, match="first frame.*holds a lost hand"):
        plain.step(poses[0], torch.tensor([True, False, True]))
    plain.step(poses[0])
    plain.step(poses[1], torch.tensor([True, False, True]))  # now there is a pose to hold
    plain.reset()
    with pytest.raises(StreamingInputError, match="first frame"):
        plain.step(poses[0], torch.tensor([True, True, False]))


@pytest.mark.parametrize("setting", [1, 2])
@pytest.mark.parametrize("masked", [True, False])
def test_predict_frames_equals_predict_at_those_frames(setting, masked):
    """predict_frames computes only the chosen frames' inputs: the same bodies as predict's at them."""
    test = tiny_data(frame="headset").test.subset(torch.arange(3))
    model = tiny_model(setting, masked)
    validity = window_validity().expand(3, 64, 3).clone()
    w, f = torch.tensor([0, 1, 2, 2, 0]), torch.tensor([63, 0, 40, 7, 25])
    C = canonical_transforms(test.batch(w).global_poses[torch.arange(5), f], "headset")  # of frame t
    for v in (None, validity):
        want = C[:, None] @ predict(model, test, validity=v)[w, f]  # predict_frames: in the frame of t
        got, q = predict_frames(model, test, w, f, validity=None if v is None else v[w])
        assert (got - want).abs().max() < 1e-5 and q.loc.shape == (5, model.latent_dim)
