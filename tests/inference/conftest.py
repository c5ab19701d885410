"""Fixtures of the inference tests: a stand-in decoder and a posterior on it."""

import pytest
import torch

from hmdlib.inference import HeadHandsLatentPosterior
from hmdlib.skeleton import HEAD_AND_HANDS
from tests.inference.toy_decoders import LinearAxisAngleDecoder


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def toy_problem():
    """(decoder, z_true (1, 3), posterior): the observations are the noise-free head/hands of decode(z_true)."""
    decoder = LinearAxisAngleDecoder(latent_dim=3, seed=0)
    z_true = torch.tensor([[0.5, -0.8, 0.3]], dtype=torch.float64)
    observed = decoder(z_true)[0, list(HEAD_AND_HANDS)]
    decoder.calls.clear()
    posterior = HeadHandsLatentPosterior(decoder, observed, latent_dim=3, dtype=torch.float64)
    return decoder, z_true, posterior
