"""The decoder's 3x4 kinematics output, the objective's 3x4 fast path and the streaming ring buffer /
packed core, each against the straightforward implementation as oracle. The kinematics itself
(:class:`hmdlib.skeleton.LevelKinematics`) is tested in tests/test_skeleton.py."""

from __future__ import annotations

import pytest
import torch

from hmdlib.geometry import se3_distance_terms
from hmdlib.models import StreamingPredictor, build_model, predict
from hmdlib.objective import elbo_terms, iwae_bound
from hmdlib.objective.elbo import _log_likelihood_from_terms
from hmdlib.skeleton import HEAD_AND_HANDS, forward_kinematics, forward_kinematics_naive
from hmdlib.training import RunConfig
from tests.models._data import tiny_data

TINY = dict(latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16)


def tiny_config(setting, **kw):
    return RunConfig(setting=setting, **{**TINY, **kw})


@pytest.fixture(scope="module")
def data():
    return tiny_data()


def test_decoder_state_dict_and_outputs_consistent():
    model = build_model(tiny_config(1))
    assert not any("kinematics" in k for k in model.state_dict())  # checkpoints unchanged
    z = torch.randn(3, 2, 6, generator=torch.Generator().manual_seed(2))
    out = model.decoder(z)
    blocks, local, root = model.decoder.rigid_transforms(z)
    torch.testing.assert_close(out.global_poses[..., :3, :], blocks, atol=0, rtol=0)
    torch.testing.assert_close(out.global_poses, forward_kinematics(local, root), atol=0, rtol=0)  # one FK
    torch.testing.assert_close(out.global_poses, forward_kinematics_naive(local, root), atol=1e-6, rtol=0)


class _Generic(torch.nn.Module):
    """The same model seen only through decode(): the objective's generic path."""

    def __init__(self, model):
        super().__init__()
        self.inner = model

    def encode(self, batch):
        return self.inner.encode(batch)

    def targets(self, batch):
        return self.inner.targets(batch)

    def decode(self, z):
        return self.inner.decode(z)


@pytest.mark.parametrize("setting", [1, 2])
def test_objective_fast_path_matches_generic_path(setting, data):
    model = build_model(tiny_config(setting))
    batch = data.train.batch(torch.arange(8))
    fast = elbo_terms(model, batch, 0.1, 2, torch.Generator().manual_seed(0))
    slow = elbo_terms(_Generic(model), batch, 0.1, 2, torch.Generator().manual_seed(0))
    for key in fast:
        torch.testing.assert_close(fast[key], slow[key], atol=1e-4, rtol=1e-5)
    g_fast = torch.autograd.grad(fast["loss"], list(model.parameters()))
    g_slow = torch.autograd.grad(slow["loss"], list(model.parameters()))
    for a, b in zip(g_fast, g_slow, strict=True):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-4)
    iw_fast = iwae_bound(model, batch, 4, torch.Generator().manual_seed(1))
    iw_slow = iwae_bound(_Generic(model), batch, 4, torch.Generator().manual_seed(1))
    torch.testing.assert_close(iw_fast, iw_slow, atol=1e-3, rtol=1e-5)
    # and the generic path is the Eq. 4-5 likelihood on 4x4 poses
    z = torch.zeros(model.latent_dim)
    t2, th2 = se3_distance_terms(model.decode(z), model.targets(batch))
    assert torch.isfinite(_log_likelihood_from_terms(t2, th2, 0.02, 0.1)).all()


@pytest.mark.parametrize(
    "overrides", [{}, {"activation": "relu", "normalization": "none"}, {"predict_root_translation": False}]
)
@pytest.mark.parametrize("setting", [1, 2])
def test_streaming_jit_and_ring_buffer_match_predict(setting, overrides, data):
    model = build_model(tiny_config(setting, **overrides))
    test = data.test.subset(torch.arange(1))
    expected = predict(model, test, canonicalize="window")[0]  # [64, 22, 4, 4]
    poses = test.batch(torch.arange(1)).global_poses[0]
    for jit in (False, True):
        stream = StreamingPredictor(model, jit=jit)
        got = torch.stack([stream.step(poses[t, list(HEAD_AND_HANDS)]) for t in range(50)])  # > 2T
        torch.testing.assert_close(got, expected[:50], atol=1e-5, rtol=1e-5)
        stream.reset()
        torch.testing.assert_close(
            stream.step(poses[0, list(HEAD_AND_HANDS)]), expected[0], atol=1e-5, rtol=1e-5
        )
