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


def test_conditioning_on_positions_is_the_exact_posterior_for_a_linear_decoder():
    """Translations linear in z: one step gives the closed-form Gaussian posterior of prior x observation."""
    from hmdlib.geometry import se3, so3
    from hmdlib.inference import InferenceInputError, condition_on_observed_positions

    g = torch.Generator().manual_seed(0)
    n, d = 5, 4
    M = torch.randn(d, 22 * 3, generator=g, dtype=torch.float64)

    def decode(z):
        return se3.from_rotation_translation(
            so3.identity((z.shape[0], 22), dtype=z.dtype), (z @ M).reshape(-1, 22, 3)
        )

    q = torch.distributions.Normal(torch.randn(n, d, generator=g, dtype=torch.float64),
                                   torch.rand(n, d, generator=g, dtype=torch.float64) + 0.5)  # fmt: skip
    observed = torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    s1 = 0.3
    post = condition_on_observed_positions(decode, q, observed, sigma_translation=s1, steps=1)
    H = M.reshape(d, 22, 3)[:, list(HEAD_AND_HANDS)].reshape(d, 9).T  # (9, d): x_obs = H z
    for i in range(n):
        P = torch.diag(q.scale[i] ** -2)
        cov = torch.linalg.inv(P + H.T @ H / s1**2)
        mean = cov @ (P @ q.loc[i] + H.T @ observed[i].reshape(9) / s1**2)
        torch.testing.assert_close(post.mean[i], mean)
        torch.testing.assert_close(post.covariance_matrix[i], cov)
    with pytest.raises(InferenceInputError, match="observed_positions"):
        condition_on_observed_positions(decode, q, observed[:, :2])


def test_conditioning_pins_the_observed_joints_of_a_nonlinear_decoder():
    """On a nonlinear decoder the iterated update moves the mean onto the observation and narrows the
    observed joints' spread far more than the other joints'."""
    from hmdlib.inference import condition_on_observed_positions, per_joint_spread
    from hmdlib.skeleton import LEGS
    from tests.inference.toy_decoders import LinearAxisAngleDecoder

    decode = LinearAxisAngleDecoder(latent_dim=16)  # more latent directions than the 9 observed numbers
    g = torch.Generator().manual_seed(1)
    z_true = torch.randn(8, 16, generator=g, dtype=torch.float64)
    observed = decode(z_true)[:, list(HEAD_AND_HANDS), :3, 3]
    q = torch.distributions.Normal(z_true + 0.3 * torch.randn(8, 16, generator=g, dtype=torch.float64),
                                   torch.full((8, 16), 0.5, dtype=torch.float64))  # fmt: skip
    post = condition_on_observed_positions(decode, q, observed, sigma_translation=0.02, steps=8)
    fit = lambda z: (decode(z)[:, list(HEAD_AND_HANDS), :3, 3] - observed).norm(dim=-1).mean()  # noqa: E731
    assert fit(post.mean) < 0.1 * fit(q.loc)
    eps = torch.randn(64, 8, 16, generator=g, dtype=torch.float64)
    z_q = q.loc + q.scale * eps
    z_post = post.mean + (post.scale_tril @ eps[..., None])[..., 0]
    before = per_joint_spread(decode(z_q.flatten(0, 1)).reshape(64, 8, 22, 4, 4).movedim(0, 1))
    after = per_joint_spread(decode(z_post.flatten(0, 1)).reshape(64, 8, 22, 4, 4).movedim(0, 1))
    hands = (after[:, list(HEAD_AND_HANDS)] / before[:, list(HEAD_AND_HANDS)]).mean()
    legs = (after[:, list(LEGS)] / before[:, list(LEGS)]).mean()
    assert hands < 0.2 and hands < 0.5 * legs
