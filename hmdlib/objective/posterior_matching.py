"""Posterior matching: an encoder of partial observations fitted to model 0's full-body posteriors (ours).

Eq. (7) with a frozen decoder (settings 3 and 4) fits ``q(z | f(x))`` by the ELBO on the full body. For a
given observation f its optimum sits where the decoder reproduces the *conditional mean* body, with a width
set by ``sigma`` and ``beta`` alone (``beta s1^2`` per joint, roughly), not by how ambiguous the body is
given f: its samples are about as diverse for the legs as for the observed hands (docs/models.md).

Posterior matching fits the same encoder instead by

    min  E_x [ KL( q_0(z | x) || q(z | f(x)) ) ],

where ``q_0`` is model 0's encoder of the full body ``x`` (frozen, from the same checkpoint as the decoder).
For a Gaussian ``q(z | f)`` the minimiser over all bodies x that share the observation f is the moment
match of the mixture of their posteriors:

    mean(f) = E[ mu_0(x) | f ],      var(f) = E[ sigma_0(x)^2 | f ] + Var[ mu_0(x) | f ],

so the spread of ``q`` is model 0's own uncertainty plus the spread, in latent space, of all the bodies
that f leaves possible: wide where the body is ambiguous given the headset, narrow where it is not. This
is the forward ("mass-covering") KL, as for the prior network of a conditional VAE (Sohn et al. 2015),
here with model 0's encoder as the posterior. This loss needs no decoding; ``beta`` is not used.

``mean_from="likelihood"`` (``RunConfig.objective = "matched_variance"``) keeps the mean of a likelihood fit
instead: ``loss = KL(q_0 || N(stop_grad(mu), sigma^2)) - log p(x | G(mu))`` over all 22 joints, so ``mu``
is a regression through the frozen decoder and ``sigma(f)^2 = E[sigma_0^2 + (mu_0(x) - mu(f))^2 | f]``, the
expected squared latent error of that mean. This one decodes the mean at every step.
"""

from __future__ import annotations

import torch
from torch.distributions import Normal, kl_divergence

from hmdlib.geometry import SIGMA_ROTATION, SIGMA_TRANSLATION
from hmdlib.objective.elbo import (
    _decoded_distance_terms,
    _log_likelihood_from_terms,
    kl_to_standard_normal,
    sample_latents,
)

Tensor = torch.Tensor

__all__ = ["posterior_matching_terms"]


def posterior_matching_terms(
    model,
    full_body_encoder,
    batch,
    generator: torch.Generator | None = None,
    sigma_translation: float = SIGMA_TRANSLATION,
    sigma_rotation: float = SIGMA_ROTATION,
    mean_from: str = "posterior",
) -> dict[str, Tensor]:
    """The posterior-matching loss on one batch, with the same report terms as :func:`elbo_terms`.

    model: an :class:`~hmdlib.models.HmdVAE` of setting 3 or 4; full_body_encoder: model 0's encoder
    (264 body features -> Normal), frozen; batch: a ``WindowBatch`` on the model's device.
    mean_from: ``"posterior"`` (posterior matching) or ``"likelihood"`` (matched variance; module docstring).
    Returns ``loss`` (differentiable: ``matching_kl``, the mean ``KL(q_0(z | x) || q(z | f(x)))`` over the
    examples, for ``"posterior"``; plus ``-log p(x | G(mu))`` with the mean held fixed in the KL for
    ``"likelihood"``), ``matching_kl``, and, detached, for monitoring: ``reconstruction`` (``log p(x | z)`` of one z ~ q, all
    22 joints), ``kl`` (``KL(q || N(0, I))``), ``elbo``, the position and angle errors of that sample
    (mean and per joint, as :func:`elbo_terms`).
    """
    if mean_from not in ("posterior", "likelihood"):
        raise ValueError(f"mean_from must be 'posterior' or 'likelihood', got {mean_from!r}")
    q = model.encode(batch)
    target = model.targets(batch)
    with torch.no_grad():
        q0 = full_body_encoder(model.target_body_features(batch))
    fit_mean = mean_from == "likelihood"
    matched = Normal(q.loc.detach(), q.scale) if fit_mean else q
    matching = kl_divergence(Normal(q0.loc, q0.scale), matched).sum(-1).mean()
    loss = matching
    if fit_mean:  # the mean by the likelihood of the body decoded from it, all 22 joints
        t2_mean, theta2_mean = _decoded_distance_terms(model, q.loc, target)
        mean_log_lik = _log_likelihood_from_terms(t2_mean, theta2_mean, sigma_translation, sigma_rotation)
        loss = loss - mean_log_lik.sum(-1).mean()
    with torch.no_grad():
        z = sample_latents(q, 1, generator)
        t2, theta2 = _decoded_distance_terms(model, z, target)
        reconstruction = (
            _log_likelihood_from_terms(t2, theta2, sigma_translation, sigma_rotation).sum(-1).mean()
        )
        kl = kl_to_standard_normal(q).mean()
        pos = torch.sqrt(t2).flatten(0, -2).mean(0)
        ang = torch.sqrt(theta2).flatten(0, -2).mean(0)
    return {
        "loss": loss,
        "matching_kl": matching.detach(),
        "reconstruction": reconstruction,
        "kl": kl,
        "elbo": reconstruction - kl,
        "position_error": pos.mean(),
        "angle_error": ang.mean(),
        "position_error_per_joint": pos,
        "angle_error_per_joint": ang,
    }
