"""The beta-VAE objective of Eq. (7) with the SE(3) likelihood of Eqs. (4)-(5), and the IWAE bound.

Per example (one frame for per-frame models, one window for sequence models),

    L_beta(x) = (1/S) sum_s log p(x | z_s) - beta KL(q(z | f(x)) || N(0, I)),   z_s ~ q(z | f(x))   (Eq. 7)

    log p(x | z) = sum_j log p(P_j | G(z)_j),
    log p(P | M) = -||t_P - t_M||^2 / (2 s1^2) - theta(R_M^T R_P)^2 / (2 s2^2) - log Z(s1, s2),
    log Z(s1, s2) = 3/2 log(2 pi s1^2) + log Z_R(s2)

(the exact normaliser of :class:`hmdlib.geometry.SE3ConcentratedGaussian`: Lebesgue measure on R^3 times
the normalised Haar measure on SO(3)). The KL is analytic,
``KL = 1/2 sum_i (mu_i^2 + sigma_i^2 - 1 - log sigma_i^2)``. With beta = 1 the objective is the ELBO.

The importance-weighted bound (Burda et al. 2016), for evaluation,

    L_K(x) = log (1/K) sum_k p(x | z_k) p(z_k) / q(z_k | f(x)),    z_k ~ q,

satisfies E[L_1] = ELBO <= E[L_K] <= E[L_{K+1}] <= log p(x).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
from torch.distributions import Normal

from hmdlib.geometry import (
    SIGMA_ROTATION,
    SIGMA_TRANSLATION,
    se3_distance_terms,
    so3,
    so3_concentrated_log_normalizer,
)

Tensor = torch.Tensor

__all__ = [
    "se3_log_normalizer",
    "joint_log_likelihood",
    "log_likelihood",
    "kl_to_standard_normal",
    "sample_latents",
    "elbo_terms",
    "iwae_bound",
]


@functools.lru_cache(maxsize=64)
def se3_log_normalizer(
    sigma_translation: float = SIGMA_TRANSLATION, sigma_rotation: float = SIGMA_ROTATION
) -> float:
    """``log Z(s1, s2) = 3/2 log(2 pi s1^2) + log Z_R(s2)`` of the per-joint SE(3) density."""
    return 1.5 * math.log(2.0 * math.pi * sigma_translation**2) + float(
        so3_concentrated_log_normalizer(sigma_rotation)
    )


def _log_likelihood_from_terms(t2: Tensor, theta2: Tensor, s1: float, s2: float) -> Tensor:
    return -0.5 * (t2 / s1**2 + theta2 / s2**2) - se3_log_normalizer(float(s1), float(s2))


def joint_log_likelihood(
    predicted: Tensor,
    target: Tensor,
    sigma_translation: float = SIGMA_TRANSLATION,
    sigma_rotation: float = SIGMA_ROTATION,
) -> Tensor:
    """``log p(P_j | M_j)`` for every joint (Eqs. 4-5 with the exact normaliser).

    predicted (the means M), target (the observed P): [..., J, 4, 4] (broadcast) -> [..., J]
    """
    t2, theta2 = se3_distance_terms(predicted, target)
    return _log_likelihood_from_terms(t2, theta2, sigma_translation, sigma_rotation)


def log_likelihood(
    predicted: Tensor,
    target: Tensor,
    sigma_translation: float = SIGMA_TRANSLATION,
    sigma_rotation: float = SIGMA_ROTATION,
) -> Tensor:
    """``log p(x | z) = sum_j log p(P_j | G(z)_j)``. [..., J, 4, 4] (broadcast) -> [...]"""
    return joint_log_likelihood(predicted, target, sigma_translation, sigma_rotation).sum(-1)


def _decoded_distance_terms(model, z: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """``se3_distance_terms(model.decode(z), target)``, without the decoder's 4x4 assembly when it has
    :meth:`~hmdlib.models.PoseDecoder.rigid_transforms` (the gradient then skips the homogeneous row)."""
    rigid = getattr(getattr(model, "decoder", None), "rigid_transforms", None)
    if rigid is None:
        return se3_distance_terms(model.decode(z), target)
    blocks = rigid(z)[0]  # [..., 22, 3, 4]
    dt = blocks[..., 3] - target[..., :3, 3]
    return (dt * dt).sum(-1), so3.squared_geodesic_angle(blocks[..., :3], target[..., :3, :3])


def kl_to_standard_normal(q: Normal) -> Tensor:
    """Analytic ``KL(q || N(0, I))`` of a diagonal Normal with batch shape [..., d] -> [...]"""
    var = q.scale**2
    return 0.5 * (q.loc**2 + var - 1.0 - torch.log(var)).sum(-1)


def sample_latents(q: Normal, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """Reparameterised draws ``z = mu + sigma * eps``. q: batch [..., d] -> [num_samples, ..., d]

    ``eps`` is drawn on the generator's device and moved to q's: with a CPU generator a run on a GPU draws
    the same noise as on the CPU (and its generator state resumes on either)."""
    device = generator.device if generator is not None else q.loc.device
    eps = torch.randn((num_samples, *q.loc.shape), generator=generator, dtype=q.loc.dtype, device=device)
    return q.loc + q.scale * eps.to(q.loc.device)


def _summed_log_likelihood(
    t2: Tensor, theta2: Tensor, s1: float, s2: float, joints: Sequence[int] | None
) -> Tensor:
    """Per-joint terms [..., 22] -> ``sum_j log p(P_j | M_j)`` over ``joints`` (None: all) [...]"""
    if joints is not None:
        index = list(joints)
        t2, theta2 = t2[..., index], theta2[..., index]
    return _log_likelihood_from_terms(t2, theta2, s1, s2).sum(-1)


def elbo_terms(
    model,
    batch,
    beta: float = 1.0,
    num_samples: int = 1,
    generator: torch.Generator | None = None,
    sigma_translation: float = SIGMA_TRANSLATION,
    sigma_rotation: float = SIGMA_ROTATION,
    likelihood_joints: Sequence[int] | None = None,
) -> dict[str, Tensor]:
    """The terms of Eq. (7) on one batch, averaged over its examples.

    model: an :class:`~hmdlib.models.HmdVAE`; batch: a ``WindowBatch`` on the model's device;
    generator: for the reparameterisation noise, on the model's device; likelihood_joints: the joints
    summed in ``log p(x | z)`` (None: all 22, the paper's; :attr:`RunConfig.likelihood_joints`). The
    errors are reported over all 22 joints either way.
    Returns a dict of tensors:

    * ``loss``: ``-mean(L_beta)``, the quantity to minimise (differentiable);
    * ``reconstruction``: ``mean((1/S) sum_s log p(x | z_s))`` in nats (differentiable);
    * ``kl``: ``mean(KL(q || N(0, I)))`` in nats (differentiable);
    * ``elbo``: ``reconstruction - kl`` (beta = 1);
    * ``position_error`` (m) and ``angle_error`` (rad): mean over joints, examples and samples of
      ``||t_pred - t_true||`` and ``theta(R_pred^T R_true)``, with their per-joint versions
      ``position_error_per_joint``, ``angle_error_per_joint`` of shape [22] (detached).
    """
    q = model.encode(batch)
    target = model.targets(batch)
    z = sample_latents(q, num_samples, generator)  # [S, ..., d]
    t2, theta2 = _decoded_distance_terms(model, z, target)  # [S, ..., 22]
    log_lik = _summed_log_likelihood(t2, theta2, sigma_translation, sigma_rotation, likelihood_joints)
    reconstruction = log_lik.mean(0).mean()
    kl = kl_to_standard_normal(q).mean()
    with torch.no_grad():
        pos = torch.sqrt(t2.detach()).flatten(0, -2).mean(0)
        ang = torch.sqrt(theta2.detach()).flatten(0, -2).mean(0)
    return {
        "loss": -(reconstruction - beta * kl),
        "reconstruction": reconstruction,
        "kl": kl,
        "elbo": (reconstruction - kl).detach(),
        "position_error": pos.mean(),
        "angle_error": ang.mean(),
        "position_error_per_joint": pos,
        "angle_error_per_joint": ang,
    }


@torch.no_grad()
def iwae_bound(
    model,
    batch,
    num_samples: int,
    generator: torch.Generator | None = None,
    sigma_translation: float = SIGMA_TRANSLATION,
    sigma_rotation: float = SIGMA_ROTATION,
    chunk_size: int = 64,
    likelihood_joints: Sequence[int] | None = None,
) -> Tensor:
    """Importance-weighted bound ``L_K`` per example (K = ``num_samples``), in nats.

    likelihood_joints: as in :func:`elbo_terms` (None: all 22 joints). Draws in chunks of ``chunk_size`` samples to bound memory. Returns [B, L] (per-frame models) or [B].
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    q = model.encode(batch)
    target = model.targets(batch)
    prior = Normal(torch.zeros_like(q.loc), torch.ones_like(q.scale))
    chunks = []
    for start in range(0, num_samples, chunk_size):
        z = sample_latents(q, min(chunk_size, num_samples - start), generator)
        t2, theta2 = _decoded_distance_terms(model, z, target)
        log_w = (
            _summed_log_likelihood(t2, theta2, sigma_translation, sigma_rotation, likelihood_joints)
            + prior.log_prob(z).sum(-1)
            - q.log_prob(z).sum(-1)
        )
        chunks.append(torch.logsumexp(log_w, 0))
    return torch.logsumexp(torch.stack(chunks), 0) - math.log(num_samples)
