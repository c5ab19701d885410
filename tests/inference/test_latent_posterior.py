"""HeadHandsLatentPosterior: the density, its vectorisation, its gradient, and MCMC on a toy decoder."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from hmdlib.geometry import SE3ConcentratedGaussian
from hmdlib.inference import (
    HeadHandsLatentPosterior,
    InferenceInputError,
    find_map,
    initial_ball,
    initial_from_samples,
    run_emcee,
    split_rhat,
)
from hmdlib.skeleton import HEAD_AND_HANDS


def test_log_prob_matches_direct_computation(toy_problem):
    decoder, z_true, posterior = toy_problem
    z = np.random.default_rng(0).standard_normal((5, 3)) * 0.3 + z_true.numpy()
    got = posterior.log_prob(z)
    assert got.dtype == np.float64 and got.shape == (5,)
    want = []
    for zi in z:
        mu = decoder(torch.from_numpy(zi[None]))[0]
        lik = sum(
            float(SE3ConcentratedGaussian(mu[j], 0.02, 0.1).log_prob(posterior.observed[k]))
            for k, j in enumerate(HEAD_AND_HANDS)
        )
        want.append(multivariate_normal(np.zeros(3), np.eye(3)).logpdf(zi) + lik)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    assert float(posterior.log_prob(z[0])) == pytest.approx(want[0], rel=1e-12)  # a single (d,) point


def test_one_decoder_call_per_evaluation(toy_problem):
    decoder, z_true, posterior = toy_problem
    z = np.random.default_rng(1).standard_normal((8, 3))
    z[3, 1] = np.nan
    out = posterior.log_prob(z)
    assert decoder.calls == [7] and out[3] == -np.inf and np.isfinite(np.delete(out, 3)).all()
    decoder.calls.clear()
    steps = 10
    run_emcee(posterior.log_prob, initial_ball(z_true[0], 16, np.random.default_rng(0), 1e-2), steps, seed=0)
    # emcee's stretch move updates the two halves of the ensemble in turn: one batched call per half-step
    assert decoder.calls == [16] + [8] * (2 * steps)


def test_torch_log_prob_gradient(toy_problem):
    _, z_true, posterior = toy_problem
    z = (z_true + 0.05 * torch.randn(4, 3, dtype=torch.float64)).requires_grad_(True)
    lp = posterior.log_prob_torch(z)
    np.testing.assert_allclose(lp.detach().numpy(), posterior.log_prob(z.detach().numpy()), rtol=1e-12)
    (grad,) = torch.autograd.grad(lp.sum(), z)
    eps = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        zn = z.detach().numpy()
        fd = (posterior.log_prob(zn + e) - posterior.log_prob(zn - e)) / (2 * eps)
        np.testing.assert_allclose(grad[:, k].numpy(), fd, rtol=1e-5, atol=1e-4)


def test_bad_arguments_raise(toy_problem):
    decoder, _, posterior = toy_problem
    with pytest.raises(InferenceInputError, match="observed"):
        HeadHandsLatentPosterior(decoder, torch.eye(4).expand(2, 4, 4), latent_dim=3)
    with pytest.raises(InferenceInputError, match="z must have shape"):
        posterior.log_prob_torch(torch.zeros(2, 4, dtype=torch.float64))
    tupled = HeadHandsLatentPosterior(
        lambda z: (decoder(z), None), posterior.observed, latent_dim=3, dtype=torch.float64
    )
    np.testing.assert_array_equal(tupled.log_prob(np.zeros((2, 3))), posterior.log_prob(np.zeros((2, 3))))
    wrong = HeadHandsLatentPosterior(lambda z: decoder(z)[:, :5], posterior.observed, latent_dim=3)
    with pytest.raises(InferenceInputError, match="decode returned shape"):
        wrong.log_prob(np.zeros((2, 3)))


def test_mcmc_recovers_the_true_latent(toy_problem):
    """The observations pin z down (posterior sd ~0.015 vs prior 1): MCMC must find z_true and the Laplace width."""
    _, z_true, posterior = toy_problem
    g = torch.Generator().manual_seed(0)
    starts = torch.randn(8, 3, generator=g, dtype=torch.float64)  # prior draws: some reach local optima
    map_ = find_map(posterior.log_prob_torch, starts, num_steps=300, lr=0.05)
    assert torch.allclose(map_.z, z_true[0], atol=0.01)
    hessian = torch.autograd.functional.hessian(lambda z: posterior.log_prob_torch(z[None])[0], map_.z)
    laplace_sd = torch.sqrt(torch.diag(torch.linalg.inv(-hessian))).numpy()

    rng = np.random.default_rng(0)
    q_samples = z_true.numpy() + 0.2 + 0.3 * rng.standard_normal((64, 3))  # a biased, too-wide "q(z | x)"
    runs = [
        run_emcee(posterior.log_prob, init, num_steps=600, burn_in=200, seed=s)
        for s, init in enumerate(
            [initial_ball(map_.z, 16, rng, 1e-3), initial_from_samples(q_samples, 16, rng)]
        )
    ]
    for r in runs:
        mean, sd = r.samples.mean(0), r.samples.std(0)
        se = sd / np.sqrt(r.effective_sample_size)
        # the prior moves the mode off z_true by ~ sd^2 |z| << sd: allow 4 standard errors plus sd / 5
        assert np.all(np.abs(mean - z_true.numpy()[0]) < 4 * se + 0.2 * laplace_sd)
        np.testing.assert_allclose(sd, laplace_sd, rtol=0.25)  # ESS ~ 300: sd known to ~5%
    # the two runs, from the MAP ball and from q, agree: R-hat over their ensemble means (one chain per run)
    ensemble_means = np.stack([r.post_burn_in().mean(1) for r in runs])
    assert np.all(split_rhat(ensemble_means) < 1.1)
