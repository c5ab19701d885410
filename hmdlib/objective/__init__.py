"""The beta-VAE objective of Eq. (7) with the SE(3) likelihood, the importance-weighted bound,
and posterior matching (ours) for the encoders of settings 3 and 4."""

from hmdlib.objective.elbo import (
    elbo_terms,
    iwae_bound,
    joint_log_likelihood,
    kl_to_standard_normal,
    log_likelihood,
    sample_latents,
    se3_log_normalizer,
)
from hmdlib.objective.posterior_matching import posterior_matching_terms

__all__ = [
    "elbo_terms",
    "iwae_bound",
    "joint_log_likelihood",
    "kl_to_standard_normal",
    "log_likelihood",
    "posterior_matching_terms",
    "sample_latents",
    "se3_log_normalizer",
]
