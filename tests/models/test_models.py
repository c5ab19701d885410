"""The five models: shapes, valid SE(3) outputs, initialisation, frozen decoders, predict and streaming."""

import pytest
import torch

from hmdlib.data.preprocess import canonical_transforms
from hmdlib.errors import CheckpointError, ConfigError, StreamingInputError
from hmdlib.geometry import se3
from hmdlib.models import HmdVAE, StreamingPredictor, build_model, predict
from hmdlib.skeleton import HEAD_AND_HANDS, forward_kinematics
from hmdlib.training import RunConfig, train
from tests.models._data import tiny_data

TINY = dict(latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16)


def tiny_config(setting, **kw):
    return RunConfig(setting=setting, **{**TINY, **kw})


@pytest.fixture(scope="module")
def data():
    return tiny_data()


@pytest.fixture(scope="module")
def model0_checkpoint(tmp_path_factory, data):
    run_dir = tmp_path_factory.mktemp("model0")
    result = train(tiny_config(0, max_epochs=1, batch_size=64, device="cpu"), data, run_dir)
    return result.checkpoint_path


@pytest.mark.parametrize("setting", [0, 1, 2])
def test_encode_decode_shapes(setting, data):
    model = build_model(tiny_config(setting))
    batch = data.train.batch(torch.arange(3))
    q = model.encode(batch)
    lead = (3,) if setting == 2 else (3, 4)  # frame_step 4: frames 3, 7, 11, 15
    assert isinstance(q, torch.distributions.Normal)
    assert q.loc.shape == (*lead, 6) and (q.scale > 0).all()
    assert model.targets(batch).shape == (*lead, 22, 4, 4)
    if setting != 2:
        torch.testing.assert_close(model.targets(batch), batch.global_poses[:, 3::4])
        every = build_model(tiny_config(setting, frame_step=1))
        assert every.targets(batch).shape == (3, 16, 22, 4, 4)
    for shape in [(), (5,), (2, 3)]:
        poses = model.decode(torch.randn(*shape, 6))
        assert poses.shape == (*shape, 22, 4, 4)


def test_decoder_outputs_valid_poses_consistent_with_forward_kinematics():
    model = build_model(tiny_config(1))
    out = model.decode_full(torch.randn(7, 6))
    R = out.global_poses[..., :3, :3]
    eye = torch.eye(3).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(7, 22), atol=1e-5)
    torch.testing.assert_close(out.global_poses[..., 3, :], torch.tensor([0.0, 0, 0, 1]).expand(7, 22, 4))
    torch.testing.assert_close(out.global_poses, forward_kinematics(out.local_rotations, out.root_position))
    torch.testing.assert_close(out.global_poses[..., 0, :3, 3], out.root_position)


def test_untrained_decoder_starts_near_the_rest_pose():
    model = build_model(tiny_config(1))
    local = model.decode_full(torch.zeros(1, 6)).local_rotations
    angle = torch.linalg.matrix_norm(local - torch.eye(3), dim=(-2, -1))
    assert angle.max() < 1.0  # offsets of the identity's 6D code, not random rotations


def test_fixed_root_uses_the_rest_pelvis():
    model = build_model(tiny_config(1, predict_root_translation=False))
    assert model.decoder.output.out_features == 132  # the paper's 22 x 6D
    root = model.decode_full(torch.randn(4, 6)).root_position
    torch.testing.assert_close(root, model.decoder.skeleton.offsets[0].float().expand(4, 3))


def test_build_model_is_seeded_and_leaves_the_global_rng_alone():
    state = torch.random.get_rng_state()
    a, b, c = (build_model(tiny_config(2, seed=s)) for s in (3, 3, 4))
    assert torch.equal(torch.random.get_rng_state(), state)
    pa, pb, pc = (torch.cat([p.flatten() for p in m.parameters()]) for m in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_sequence_encoder_sees_the_last_history_frames(data):
    model = build_model(tiny_config(2))
    batch = data.test.batch(torch.arange(2))  # L = 64 > T = 16
    x = model.encoder_inputs(batch)
    assert x.shape == (2, 16, 36)
    hh = batch.head_and_hands_features().flatten(-2)
    torch.testing.assert_close(x, hh[:, -16:])
    short = data.train.batch(torch.arange(2))
    short.global_poses = short.global_poses[:, :8]
    with pytest.raises(ValueError, match="16 frames"):
        model.encoder_inputs(short)


def test_frozen_decoder_is_model_0s_and_gets_no_gradient(model0_checkpoint, data):
    model0 = torch.load(model0_checkpoint, weights_only=True)["model_state"]
    for setting in (3, 4):
        model = build_model(tiny_config(setting, decoder_checkpoint=str(model0_checkpoint)))
        for k, v in model.decoder.state_dict().items():
            torch.testing.assert_close(v, model0[f"decoder.{k}"])
        assert not any(p.requires_grad for p in model.decoder.parameters())
        assert all(p.requires_grad for p in model.encoder.parameters())


def test_frozen_decoder_errors(model0_checkpoint, tmp_path):
    with pytest.raises(ConfigError, match="decoder_checkpoint"):
        build_model(tiny_config(3))
    with pytest.raises(CheckpointError, match="latent_dim"):
        build_model(tiny_config(3, latent_dim=7, decoder_checkpoint=str(model0_checkpoint)))
    with pytest.raises(CheckpointError, match="does not exist"):
        build_model(tiny_config(4, decoder_checkpoint=str(tmp_path / "missing.pt")))


def test_frozen_decoder_must_come_from_setting_0(data, tmp_path):
    ckpt = train(tiny_config(1, max_epochs=1, device="cpu"), data, tmp_path / "m1").checkpoint_path
    with pytest.raises(CheckpointError, match="setting 1"):
        build_model(tiny_config(3, decoder_checkpoint=str(ckpt)))


@pytest.mark.parametrize("setting", [0, 1, 2])
def test_predict_every_frame(setting, data):
    model = build_model(tiny_config(setting))
    test = data.test.subset(torch.arange(3))
    out = predict(model, test, mode="mean", batch_size=2, canonicalize="window")
    assert out.shape == (3, 64, 22, 4, 4)
    # frame t of window i, recomputed by hand from its own inputs
    batch = test.batch(torch.arange(3))
    t = 40 if setting == 2 else 5
    if setting == 2:
        x = batch.head_and_hands_features().flatten(-2)[:, t - 15 : t + 1]
    else:
        x = (batch.body_features() if setting == 0 else batch.head_and_hands_features()).flatten(-2)[:, t]
    with torch.no_grad():
        expected = model.decode(model.encode_features(x).loc)
    torch.testing.assert_close(out[:, t], expected, atol=1e-5, rtol=1e-5)


def test_predict_pads_the_first_frames_by_repeating_the_first(data):
    model = build_model(tiny_config(2))
    test = data.test.subset(torch.arange(2))
    out = predict(model, test, canonicalize="window")
    hh = test.batch(torch.arange(2)).head_and_hands_features().flatten(-2)
    t = 3
    x = torch.cat([hh[:, :1].expand(2, 15 - t, 36), hh[:, : t + 1]], 1)
    with torch.no_grad():
        expected = model.decode(model.encode_features(x).loc)
    torch.testing.assert_close(out[:, t], expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("setting", [0, 1, 2])
def test_predict_feeds_each_frame_in_its_own_canonical_frame(setting, data):
    """Frame t is generated as in training: inputs (and history) in the canonical frame of t, mapped back."""
    model = build_model(tiny_config(setting))
    test = data.test.subset(torch.arange(2))
    out = predict(model, test, batch_size=1)
    poses = test.batch(torch.arange(2)).global_poses
    t = 40
    C = canonical_transforms(poses[:, t], test.frame, test.keep_height)  # [2, 4, 4]
    if setting == 0:
        x = se3.to_features(C[:, None] @ poses[:, t]).flatten(-2)
    else:
        frames = slice(t - 15, t + 1) if setting == 2 else slice(t, t + 1)
        hh = C[:, None, None] @ poses[:, frames][:, :, list(HEAD_AND_HANDS)]
        x = se3.to_features(hh).flatten(-2)
        x = x if setting == 2 else x[:, 0]
    with torch.no_grad():
        expected = se3.inverse(C)[:, None] @ model.decode(model.encode_features(x).loc)
    torch.testing.assert_close(out[:, t], expected, atol=1e-4, rtol=1e-4)
    # the last frame is already in its own frame: both framings agree there
    window = predict(model, test, canonicalize="window")
    torch.testing.assert_close(out[:, -1], window[:, -1], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="canonicalize"):
        predict(model, test, canonicalize="world")


def test_predict_samples(data):
    model = build_model(tiny_config(1))
    test = data.test.subset(torch.arange(2))
    a = predict(model, test, mode="sample", num_samples=3, generator=torch.Generator().manual_seed(0))
    b = predict(model, test, mode="sample", num_samples=3, generator=torch.Generator().manual_seed(0))
    assert a.shape == (3, 2, 64, 22, 4, 4) and torch.equal(a, b)
    assert predict(model, test, mode="sample").shape == (2, 64, 22, 4, 4)
    with pytest.raises(ValueError, match="mode"):
        predict(model, test, mode="median")


@pytest.mark.parametrize("setting", [1, 2])
def test_streaming_matches_predict(setting, data):
    model = build_model(tiny_config(setting))
    test = data.test.subset(torch.arange(1))
    expected = predict(model, test, canonicalize="window")[0]  # the stream is in one fixed frame
    poses = test.batch(torch.arange(1)).global_poses[0]
    stream = StreamingPredictor(model)
    got = torch.stack([stream.step(poses[t, list(HEAD_AND_HANDS)]) for t in range(30)])
    torch.testing.assert_close(got, expected[:30], atol=1e-5, rtol=1e-5)
    stream.reset()
    torch.testing.assert_close(
        stream.step(se3.to_features(poses[0, list(HEAD_AND_HANDS)])), expected[0], atol=1e-5, rtol=1e-5
    )


def test_hmdvae_rejects_bad_setting():
    model = build_model(tiny_config(1))
    with pytest.raises(ValueError, match="setting"):
        HmdVAE(7, model.encoder, model.decoder)
    with pytest.raises(ValueError, match="setting 0"):
        StreamingPredictor(build_model(tiny_config(0)))


@pytest.mark.parametrize(("setting", "jit"), [(1, False), (1, True), (2, False), (2, True)])
def test_headset_streaming_matches_predict_and_is_equivariant_to_the_world_frame(setting, jit):
    """A live stream in world coordinates: each step canonicalises by the newest head pose, as in training."""
    data = tiny_data(frame="headset")
    model = build_model(tiny_config(setting).replace(frame="headset"))
    test = data.test.subset(torch.arange(1))
    expected = predict(model, test)[0]  # canonicalize="frame": each t in the headset frame of t
    poses = test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)]  # [64, 3, 4, 4]
    stream = StreamingPredictor(model, jit=jit, canonicalize="headset")
    got = torch.stack([stream.step(poses[t]) for t in range(24)])
    torch.testing.assert_close(got, expected[:24], atol=1e-4, rtol=1e-4)
    # the same stream in another world frame (a yaw and a shift) gives the same body in that frame
    G = se3.from_rotation_translation(
        torch.tensor([[0.6, 0.0, 0.8], [0.0, 1.0, 0.0], [-0.8, 0.0, 0.6]]), torch.tensor([3.0, 0.0, -2.0])
    )
    stream.reset()
    moved = torch.stack([stream.step(G @ poses[t]) for t in range(24)])
    torch.testing.assert_close(moved, G @ got, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="canonicalize"):
        StreamingPredictor(model, canonicalize="pelvis")


def test_streaming_canonical_frame_equals_the_preprocessing_one():
    """The jit stream's trigonometry-free C (and C^-1) against canonical_transform_from_reference,
    for random head poses and for a head looking straight down (+Z vertical: the +Y fallback)."""
    from hmdlib.data.preprocess import canonical_transform_from_reference
    from hmdlib.geometry import so3
    from hmdlib.models.streaming import _canonical_frame

    g = torch.Generator().manual_seed(0)
    rotations = [so3.exp(torch.randn(3, generator=g)) for _ in range(20)]
    rotations.append(so3.exp(torch.tensor([torch.pi / 2, 0.0, 0.0])))  # +Z points down
    for R in rotations:
        head = se3.from_rotation_translation(R, torch.randn(3, generator=g))
        C, C_inv = torch.tensor(_canonical_frame(head)).view(2, 4, 4)
        torch.testing.assert_close(C, canonical_transform_from_reference(head), atol=1e-6, rtol=0)
        torch.testing.assert_close(C_inv @ C, torch.eye(4), atol=1e-6, rtol=0)


def test_jit_streaming_snapshots_the_weights_and_follows_the_dtype():
    """jit=True copies every weight (later training does not leak into it), works in float64, and a
    head pose without any heading (lost tracking: zero rotation) gives the eager path's finite answer."""
    model = build_model(tiny_config(2))
    poses = torch.eye(4).expand(3, 4, 4).clone()
    poses[:, :3, 3] = torch.tensor([[0.0, 1.6, 0.1], [-0.3, 1.0, 0.2], [0.3, 1.0, 0.2]])
    stream = StreamingPredictor(model, jit=True)
    before = torch.stack([stream.step(poses) for _ in range(3)])
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1)
    stream.reset()
    torch.testing.assert_close(torch.stack([stream.step(poses) for _ in range(3)]), before)
    double = build_model(tiny_config(2)).double()
    for canonicalize in (None, "headset"):
        got = StreamingPredictor(double, jit=True, canonicalize=canonicalize).step(poses.double())
        want = StreamingPredictor(double, canonicalize=canonicalize).step(poses.double())
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, want, atol=1e-9, rtol=1e-9)
    world = build_model(tiny_config(2).replace(frame="headset"))
    no_heading = poses.clone()  # the head looks straight up: its forward axis has no horizontal part
    no_heading[0, :3, :3] = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    traced = StreamingPredictor(world, jit=True, canonicalize="headset").step(no_heading)
    eager = StreamingPredictor(world, canonicalize="headset").step(no_heading)
    assert torch.isfinite(traced).all()
    torch.testing.assert_close(traced, eager, atol=1e-4, rtol=1e-4)
    lost = poses.clone()  # a runtime's "lost tracking" zero matrix is not a rotation: rejected, not streamed
    lost[0, :3, :3] = 0.0
    for jit in (True, False):
        with pytest.raises(StreamingInputError, match="not a rotation"):
            StreamingPredictor(world, jit=jit, canonicalize="headset").step(lost)
