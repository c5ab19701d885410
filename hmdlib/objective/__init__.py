"""The beta-VAE objective of Eq. (7) with the SE(3) likelihood, and the importance-weighted bound."""
