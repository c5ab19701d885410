"""The objective of Eq. (7): likelihood, KL, ELBO terms and the importance-weighted bound."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from hmdlib.data.windows import WindowBatch
from hmdlib.geometry import SE3ConcentratedGaussian, se3, so3
from hmdlib.models import build_model
from hmdlib.objective import (
    elbo_terms,
    iwae_bound,
    joint_log_likelihood,
    kl_to_standard_normal,
    log_likelihood,
    sample_latents,
    se3_log_normalizer,
)
from hmdlib.training import RunConfig
from tests.models._data import tiny_data


def random_poses(shape, generator, scale=1.0):
    R = so3.exp(scale * torch.randn(*shape, 3, generator=generator, dtype=torch.float64))
    t = torch.randn(*shape, 3, generator=generator, dtype=torch.float64)
    return se3.from_rotation_translation(R, t)


@pytest.mark.parametrize("sigmas", [(0.02, 0.1), (0.5, 1.0)])
def test_likelihood_matches_the_geometry_density(sigmas):
    g = torch.Generator().manual_seed(1)
    mean = random_poses((4, 22), g)
    # targets near the mean, so the density is not negligible
    xi = torch.randn(4, 22, 6, generator=g, dtype=torch.float64) * torch.tensor(
        [*[sigmas[0]] * 3, *[sigmas[1]] * 3]
    )
    target = mean @ se3.exp(xi)
    ours = joint_log_likelihood(mean, target, *sigmas)
    ref = SE3ConcentratedGaussian(mean, *sigmas).log_prob(target)
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(log_likelihood(mean, target, *sigmas), ref.sum(-1), rtol=1e-10, atol=1e-7)
    assert se3_log_normalizer(*sigmas) == pytest.approx(SE3ConcentratedGaussian(mean, *sigmas).log_normalizer)


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(2)
    q = Normal(torch.randn(5, 3, 7, generator=g), torch.exp(torch.randn(5, 3, 7, generator=g)))
    ref = kl_divergence(q, Normal(torch.zeros(7), torch.ones(7))).sum(-1)
    torch.testing.assert_close(kl_to_standard_normal(q), ref)
    assert kl_to_standard_normal(Normal(torch.zeros(4), torch.ones(4))).item() == pytest.approx(0.0, abs=1e-7)


def test_sample_latents_has_the_posterior_moments():
    q = Normal(torch.tensor([1.0, -2.0]), torch.tensor([0.5, 2.0]))
    z = sample_latents(q, 20000, torch.Generator().manual_seed(3))
    assert z.shape == (20000, 2)
    # 5 standard errors
    torch.testing.assert_close(z.mean(0), q.loc, atol=5 * 2.0 / math.sqrt(20000), rtol=0)
    torch.testing.assert_close(z.std(0), q.scale, rtol=0.03, atol=0)


@pytest.fixture(scope="module")
def tiny_model_and_batch():
    config = RunConfig(setting=1, latent_dim=4, num_blocks=1, hidden_dim=32, frame_step=1, seed=0)
    model = build_model(config).eval()
    full = tiny_data().validation.batch(torch.arange(2))
    batch = WindowBatch(full.global_poses[:, -3:], full.local_rotations[:, -3:])  # 6 frames: fast
    return model, batch


def test_elbo_terms_are_consistent(tiny_model_and_batch):
    model, batch = tiny_model_and_batch
    g = torch.Generator().manual_seed(4)
    terms = elbo_terms(model, batch, beta=0.1, num_samples=2, generator=g)
    expected = {"loss", "reconstruction", "kl", "elbo", "position_error", "angle_error"}
    assert expected <= set(terms)
    assert terms["loss"].item() == pytest.approx(
        -(terms["reconstruction"] - 0.1 * terms["kl"]).item(), rel=1e-6
    )
    assert terms["elbo"].item() == pytest.approx((terms["reconstruction"] - terms["kl"]).item(), rel=1e-6)
    assert terms["position_error_per_joint"].shape == (22,)
    assert terms["angle_error_per_joint"].shape == (22,)
    # the error terms are the mean distances of the decoded samples, recomputed here independently
    g = torch.Generator().manual_seed(4)
    q = model.encode(batch)
    z = sample_latents(q, 2, g)
    pred = model.decode(z)
    target = model.targets(batch)
    pos = torch.linalg.vector_norm(pred[..., :3, 3] - target[..., :3, 3], dim=-1)
    assert terms["position_error"].item() == pytest.approx(pos.mean().item(), rel=1e-5)
    ang = so3.geodesic_angle(pred[..., :3, :3], target[..., :3, :3])
    assert terms["angle_error"].item() == pytest.approx(ang.mean().item(), rel=1e-3, abs=1e-5)
    rec = log_likelihood(pred, target).mean()
    assert terms["reconstruction"].item() == pytest.approx(rec.item(), rel=1e-5)
    terms["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(gr).all() for gr in grads)
    model.zero_grad(set_to_none=True)


def repeated_frame(batch, n):
    """One frame of ``batch`` repeated n times: n independent draws in one vectorised call."""
    poses = batch.global_poses[:1, -1:].expand(1, n, 22, 4, 4).contiguous()
    return WindowBatch(poses, batch.local_rotations[:1, -1:].expand(1, n, 22, 3, 3).contiguous())


def test_iwae_one_sample_equals_the_elbo_in_expectation(tiny_model_and_batch):
    model, batch = tiny_model_and_batch
    g = torch.Generator().manual_seed(5)
    draws = iwae_bound(model, repeated_frame(batch, 2000), 1, g)[0]  # 2000 draws of L_1 for one frame
    with torch.no_grad():
        one = repeated_frame(batch, 1)
        q = model.encode(one)
        z = sample_latents(q, 4000, g)
        elbo = (log_likelihood(model.decode(z), model.targets(one)).mean(0) - kl_to_standard_normal(q))[0, 0]
        elbo_se = log_likelihood(model.decode(z), model.targets(one)).std(0)[0, 0] / math.sqrt(4000)
    se = draws.std() / math.sqrt(draws.numel())
    assert abs(draws.mean() - elbo) <= 5 * torch.sqrt(se**2 + elbo_se**2)


def test_iwae_increases_with_k(tiny_model_and_batch):
    model, batch = tiny_model_and_batch
    g = torch.Generator().manual_seed(6)
    rep = repeated_frame(batch, 50)
    bounds = {K: iwae_bound(model, rep, K, g).mean() for K in (1, 8, 64)}  # mean of 50 draws of L_K
    assert bounds[1] < bounds[8] < bounds[64]
    # and below L_1024, nearer log p(x) (monotonicity again: this model has no closed-form log p(x))
    assert bounds[64] <= iwae_bound(model, repeated_frame(batch, 2), 1024, g, chunk_size=512).mean() + 1e-3


def test_iwae_rejects_zero_samples(tiny_model_and_batch):
    model, batch = tiny_model_and_batch
    with pytest.raises(ValueError, match="num_samples"):
        iwae_bound(model, batch, 0)


def test_elbo_and_iwae_restricted_to_the_observed_joints(tiny_model_and_batch):
    """likelihood_joints sums log p over those joints only; the reported errors stay over all 22."""
    from hmdlib.skeleton import HEAD_AND_HANDS

    model, batch = tiny_model_and_batch
    full = elbo_terms(model, batch, num_samples=3, generator=torch.Generator().manual_seed(2))
    part = elbo_terms(
        model,
        batch,
        num_samples=3,
        generator=torch.Generator().manual_seed(2),
        likelihood_joints=HEAD_AND_HANDS,
    )
    with torch.no_grad():
        q = model.encode(batch)
        z = sample_latents(q, 3, torch.Generator().manual_seed(2))
        per_joint = joint_log_likelihood(model.decode(z), model.targets(batch))  # [S, B, L, 22]
    expected = per_joint[..., list(HEAD_AND_HANDS)].sum(-1).mean()
    assert part["reconstruction"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert full["reconstruction"].item() == pytest.approx(per_joint.sum(-1).mean().item(), rel=1e-5)
    assert part["kl"].item() == pytest.approx(full["kl"].item(), rel=1e-6)
    torch.testing.assert_close(part["position_error_per_joint"], full["position_error_per_joint"])
    # the bound from the same draws, computed here: logsumexp of the observed joints' log p + log prior - log q
    iw_part = iwae_bound(model, batch, 4, torch.Generator().manual_seed(3), likelihood_joints=HEAD_AND_HANDS)
    with torch.no_grad():
        z = sample_latents(q, 4, torch.Generator().manual_seed(3))
        per_joint = joint_log_likelihood(model.decode(z), model.targets(batch))
        prior = torch.distributions.Normal(torch.zeros_like(q.loc), torch.ones_like(q.scale))
        log_w = per_joint[..., list(HEAD_AND_HANDS)].sum(-1) + (prior.log_prob(z) - q.log_prob(z)).sum(-1)
    torch.testing.assert_close(iw_part, torch.logsumexp(log_w, 0) - math.log(4), rtol=1e-5, atol=1e-4)


def test_iwae_converges_to_log_px_computed_by_quadrature():
    """A model with d = 2: log p(x) = log of the integral of p(x | z) N(z; 0, I) over a grid (two grids, the
    second 10 sd around the posterior, must agree). With q the posterior's moment-matched Gaussian, 1.5x
    wider, L_1 < L_10 < L_2000 and L_2000 reaches log p(x) from below: a wrong prior, q or likelihood term
    in the bound would be off by nats."""
    s1, s2 = 0.5, 1.0  # a posterior broad enough for the grid (sd about 0.1)
    config = RunConfig(setting=1, latent_dim=2, num_blocks=1, hidden_dim=32, frame_step=1, seed=0)
    model = build_model(config).double().eval()
    full = tiny_data().validation.batch(torch.arange(1))
    one = WindowBatch(full.global_poses[:, -1:].double(), full.local_rotations[:, -1:].double())

    def log_px(lo, hi, n=201):
        axes = [torch.linspace(float(lo[k]), float(hi[k]), n, dtype=torch.float64) for k in range(2)]
        z = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
        ll = log_likelihood(model.decode(z[:, None, None]), model.targets(one), s1, s2)[:, 0, 0]
        log_joint = ll + Normal(0.0, 1.0).log_prob(z).sum(-1)
        area = math.prod(float(a[1] - a[0]) for a in axes)
        w = torch.softmax(log_joint, 0)[:, None]
        mean = (w * z).sum(0)
        return float(torch.logsumexp(log_joint, 0)) + math.log(area), mean, ((w * (z - mean) ** 2).sum(0)).sqrt()

    with torch.no_grad():
        coarse, mean, sd = log_px(torch.full((2,), -6.0), torch.full((2,), 6.0))
        exact, mean, sd = log_px(mean - 10 * sd, mean + 10 * sd)
        assert abs(coarse - exact) < 0.05
        model.encoder.output.weight.zero_()  # q(z | x) = N(mean, (1.5 sd)^2) whatever x
        model.encoder.output.bias.copy_(torch.cat([mean, (1.5 * sd).square().log()]))
        g = torch.Generator().manual_seed(0)
        rep = repeated_frame(one, 10)
        bounds = {K: iwae_bound(model, rep, K, g, s1, s2, chunk_size=1000)[0] for K in (1, 10, 2000)}
    means = {K: float(b.mean()) for K, b in bounds.items()}
    assert means[1] < means[10] < means[2000]
    se = float(bounds[2000].std()) / math.sqrt(10)
    assert exact - 0.05 < means[2000] < exact + 4 * se + 1e-3
    assert means[1] < exact - 0.5  # the ELBO's gap is visible at this width of q
