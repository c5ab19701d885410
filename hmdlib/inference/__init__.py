"""Inference: latent-space MCMC with emcee, diagnostics, diversity of posterior samples."""
