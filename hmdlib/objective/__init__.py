"""The beta-VAE objective of Eq. (7) with the SE(3) likelihood, and the importance-weighted bound."""

from hmdlib.objective.elbo import (
    elbo_terms,
    iwae_bound,
    joint_log_likelihood,
    kl_to_standard_normal,
    log_likelihood,
    sample_latents,
    se3_log_normalizer,
)

__all__ = [
    "elbo_terms",
    "iwae_bound",
    "joint_log_likelihood",
    "kl_to_standard_normal",
    "log_likelihood",
    "sample_latents",
    "se3_log_normalizer",
]
